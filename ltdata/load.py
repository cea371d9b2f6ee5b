"""`ltdata.load(path)`: one object for notebooks over an ltdata store or a LeRobot v3.0 dataset.

    >>> ds = ltdata.load("out/store")          # or a published dataset folder
    >>> ds.kind, len(ds), ds.fps, ds.cameras
    >>> ep = ds[0]; ep.instruction, ep.length
    >>> ep.columns["observation.state"]        # (length, 2) numpy
    >>> ep.frames("main")[10]                  # decoded on access (HxWx3 uint8)

Episodes are the unit: for a store, one per labeled segment when segments exist, else one per
synced run; for a LeRobot dataset, its episodes. Frames are lazy: nothing is decoded until
indexed. Column names are LeRobot's in both cases (``schema`` maps them), so code written
against one works on the other.
"""

from __future__ import annotations

import sys
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np
import pyarrow as pa

from . import schema
from .errors import LtdataError
from .formats import lerobot as lr
from .frames import Resize, read_frames
from .store import Store


class LazyFrames(Sequence[np.ndarray]):
    """A sequence of frames decoded on access: ``frames[i]``, ``frames[a:b]`` or ``frames.all()``."""

    def __init__(self, n: int, fetch: Callable[[list[int]], np.ndarray]):
        self._n, self._fetch = n, fetch

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return self._fetch(list(range(*i.indices(self._n))))
        if not -self._n <= i < self._n:
            raise IndexError(i)
        return self._fetch([i % self._n])[0]

    def all(self) -> np.ndarray:
        return self._fetch(list(range(self._n)))


@dataclass
class Episode:
    """One episode: its instruction, numeric columns (LeRobot names) and lazy frames per camera."""

    index: int
    instruction: str
    length: int
    columns: dict[str, np.ndarray]
    info: dict[str, Any]
    _frames: dict[str, Callable[[], LazyFrames]]

    @property
    def cameras(self) -> list[str]:
        return list(self._frames)

    def frames(self, camera: str | None = None) -> LazyFrames:
        camera = camera or self.cameras[0]
        if camera not in self._frames:
            raise LtdataError(f"no camera {camera!r}; this episode has {self.cameras}")
        return self._frames[camera]()


class Dataset(Sequence[Episode]):
    """What :func:`load` returns: ``kind`` ("store" | "lerobot"), ``fps``, ``cameras``,
    ``instructions`` (one per episode), and the episodes by index or iteration."""

    def __init__(self, kind: str, path: Path, fps: float, cameras: list[str], episodes: list[Callable[[], Episode]],
                 instructions: list[str]):
        self.kind, self.path, self.fps, self.cameras = kind, path, fps, cameras
        self._episodes = episodes
        self.instructions = instructions

    def __len__(self) -> int:
        return len(self._episodes)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self._episodes[k]() for k in range(*i.indices(len(self)))]
        return self._episodes[i]()

    def __iter__(self) -> Iterator[Episode]:
        return (make() for make in self._episodes)

    def __repr__(self) -> str:
        return (f"<ltdata {self.kind} {self.path}: {len(self)} episodes, {len(set(self.instructions))} instructions, "
                f"{self.fps:g} Hz, cameras {self.cameras}>")


def load(path: str | Path, *, image_size: tuple[int, int] | None = None) -> Dataset:
    """Open a store or a LeRobot v3.0 dataset (detected from its files).

    ``image_size=(width, height)`` resizes store frames (default: the pipeline's output size);
    LeRobot frames come as stored.
    """
    path = Path(path)
    if Store(path).exists():
        return _load_store(Store.open(path), image_size)
    if lr.is_lerobot_dataset(path):
        return _load_lerobot(path)
    raise LtdataError(f"{path}: neither an ltdata store (store.json) nor a LeRobot v3.0 dataset (meta/info.json)")


def _load_store(store: Store, image_size: tuple[int, int] | None) -> Dataset:
    info = store.info()
    out = info.pipeline.get("output", {})
    width, height = image_size or (out.get("image_width", 0), out.get("image_height", 0))
    resize = Resize(width, height)
    eps = {r["episode_id"]: r for r in store.episodes().to_pylist()}
    segments = store.segments()
    if segments is not None:
        items = [(s["episode_id"], s["run"], s["first_step"], s["last_step"], s["instruction"]) for s in segments.to_pylist()]
    else:
        items = [(r["episode_id"], r["run"], 0, r["n_steps"] - 1, "") for r in store.runs().to_pylist()]
    cameras = list(next(iter(eps.values()))["cameras"]) if eps else []

    def make(i: int) -> Callable[[], Episode]:
        eid, run, a, b, text = items[i]

        def build() -> Episode:
            steps = store.steps(eid).to_pandas()
            sel = steps[(steps["run"] == run) & (steps["step"] >= a) & (steps["step"] <= b)]
            cols = {f.lerobot: np.stack(sel[f.store].to_numpy()) for f in schema.VECTOR_FEATURES}
            for c in sel.columns:
                if c.startswith("extra."):
                    cols[schema.lerobot_extra_key(c[len("extra."):])] = sel[c].to_numpy()
            frames = {}
            for cam in eps[eid]["cameras"]:
                idx = sel[schema.frame_index_col(cam)].to_numpy()

                def lazy(idx=idx, cam=cam) -> LazyFrames:
                    src, table = store.frame_source(eid, cam), store.frames(eid, cam)
                    return LazyFrames(len(idx), lambda ks: read_frames(src, table, idx[ks], resize))

                frames[cam] = lazy
            return Episode(i, text, len(sel), cols, {"episode_id": eid, "run": run, "first_step": a, "last_step": b}, frames)

        return build

    return Dataset("store", store.root, info.control_rate_hz, cameras, [make(i) for i in range(len(items))],
                   [it[4] for it in items])


def _load_lerobot(root: Path) -> Dataset:
    info = lr.read_info(root)
    fps = info["fps"]
    eps = lr.read_episodes(root).to_pylist()
    data = lr.read_data(root)
    order = np.argsort(data.column("index").to_numpy(), kind="stable")
    video_keys = [k for k, v in info["features"].items() if v["dtype"] == "video"]
    prefix = schema.lerobot_image_key("")
    cameras = [k[len(prefix):] if k.startswith(prefix) else k for k in video_keys]
    value_keys = [k for k, v in info["features"].items() if v["dtype"] not in ("video", "image")]

    def make(row: dict[str, Any]) -> Callable[[], Episode]:
        def build() -> Episode:
            sel = order[row["dataset_from_index"]:row["dataset_to_index"]]
            part = data.take(pa.array(sel, pa.int64()))
            cols = {}
            for k in value_keys:
                col = part.column(k)
                nested = pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type)
                cols[k] = np.stack(col.to_numpy(zero_copy_only=False)) if nested else col.to_numpy()
            frames = {}
            for cam, key in zip(cameras, video_keys):
                path = root / lr.VIDEO_PATH.format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                   file_index=row[f"videos/{key}/file_index"])
                t0 = row[f"videos/{key}/from_timestamp"]

                def lazy(path=path, t0=t0) -> LazyFrames:
                    return LazyFrames(row["length"], lambda ks: np.stack(
                        _frames_at(path, [t0 + k / fps for k in ks])))

                frames[cam] = lazy
            return Episode(row["episode_index"], row["tasks"][0] if row["tasks"] else "", row["length"], cols,
                           {k: v for k, v in row.items() if not k.startswith("stats/")}, frames)

        return build

    return Dataset("lerobot", root, fps, cameras, [make(r) for r in eps], [r["tasks"][0] if r["tasks"] else "" for r in eps])


def _frames_at(path: Path, times: list[float]) -> list[np.ndarray]:
    """Frames at the given times in any order (decoded in time order, returned as asked)."""
    uniq = sorted(set(times))
    got = dict(zip(uniq, lr.iter_video_frames(path, uniq)))
    return [got[t] for t in times]


class _CallableModule(types.ModuleType):
    """Importing the submodule makes it the package's `load` attribute; calling it must still load."""

    def __call__(self, path: str | Path, **kw: Any) -> Dataset:
        return load(path, **kw)


sys.modules[__name__].__class__ = _CallableModule
