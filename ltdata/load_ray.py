"""A store or a LeRobot v3.0 dataset as a `ray.data.Dataset` of steps (``ltdata.to_ray_dataset``).

One read task per episode, through `ltdata.load` (the one reader of both kinds), so each episode's
video is opened once, by the worker that reads it. Ray Data's own ``ray.data.read_lerobot`` reads
the LeRobot datasets ltdata publishes too (tests/executor/test_executor_ray.py shows it); this one also
reads stores and needs neither torchcodec nor LeRobot on the workers.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .extras import require_extra


def to_ray_dataset(path: str | Path, *, camera: str | None = None, images: bool = True,
                   episodes: list[int] | None = None) -> Any:
    """Steps as rows: episode_index, frame_index, instruction, every numeric column (LeRobot names),
    and, with `images`, the `camera`'s frame (first camera by default) as "image", uint8 HxWx3."""
    ray = require_extra("ray", "ray", "ltdata.to_ray_dataset")
    from .load import load

    path = Path(path).resolve()
    ds = load(path)
    chosen = list(range(len(ds))) if episodes is None else [int(e) for e in episodes]
    for e in chosen:
        if not 0 <= e < len(ds):
            raise IndexError(f"{path}: no episode {e} (it has {len(ds)})")
    camera = camera or (ds.cameras[0] if ds.cameras and images else None)
    read = _EpisodeRows(str(path), camera if images else None)
    return ray.data.from_items([{"episode": e} for e in chosen], override_num_blocks=max(1, len(chosen))).flat_map(read)


class _EpisodeRows:
    """The flat_map body (a class: Ray ships its fields, not a closure over the driver's objects)."""

    def __init__(self, path: str, camera: str | None):
        self.path, self.camera = path, camera

    def __call__(self, item: dict[str, Any]) -> Iterator[dict[str, Any]]:
        from .load import load

        ep = load(self.path)[int(item["episode"])]
        frames = ep.frames(self.camera).all() if self.camera else None
        for t in range(ep.length):
            row: dict[str, Any] = {"episode_index": ep.index, "frame_index": t, "instruction": ep.instruction}
            row.update({k: v[t] for k, v in ep.columns.items()})
            if frames is not None:
                row["image"] = frames[t]
            yield row
