"""`ltdata publish --format rlds`: the RLDS side of the publish stage (ltdata.formats.base).

The registry holds an unbound ``RldsFormat``; ``bind`` gives the one configured by the pipeline's
[rlds] section and the store's primary camera, which travels to the publish workers, whose sinks
JPEG-encode frames and serialize whole episodes; the parent only appends records to shards.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ...config import RldsConfig
from ...errors import LtdataError, UsageError
from ...store import Store, atomic_write_bytes
from ..plan import Job, PlannedEpisode, PublishedEpisode
from .encode import EpisodeEncoder, RldsEpisode
from .mapping import IMPORTED_REWARD, IMPORTED_TERMINAL
from .reader import find_dataset
from .spec import RLDS_SPLITS, RldsSpec, check_dataset_name, check_jpeg_quality
from .values import encode_jpeg
from .writer import ShardWriter

if TYPE_CHECKING:
    from ...config import Pipeline
    from ...store import Store


class _RldsSink:
    """Worker side of `publish --format rlds`: JPEG-encodes each frame as it arrives and, once the
    episode is complete, serializes it (TFDS) into one record piece file. Everything costly runs
    in the publish workers; the parent only appends the bytes to shards."""

    def __init__(self, spec: RldsSpec, work_dir: Path, key: str, store_root: Path | None):
        self.spec, self.key, self.store_root = spec, key, store_root
        self.path = work_dir / f"{hashlib.blake2b(key.encode(), digest_size=10).hexdigest()}.record"
        self.frames: dict[str, list[bytes]] = {}

    def add_frame(self, camera: str, rgb: np.ndarray) -> None:
        self.frames.setdefault(camera, []).append(encode_jpeg(rgb, self.spec.jpeg_quality))

    def finish(self, episode: PublishedEpisode) -> dict[str, Any]:
        rec = _published_episode(episode, self.frames, self.spec.cameras[0])
        if self.store_root is not None:
            rec.reward, rec.is_terminal = imported_flags(Store(self.store_root), episode.planned)
        atomic_write_bytes(self.path, EpisodeEncoder(self.spec).encode(rec, self.key))
        return {"pieces": {"record": {"path": str(self.path)}}, "split": rec.split, "steps": rec.n_steps,
                "tasks": sorted({t for t in rec.instructions if t})}

    def abort(self) -> None:
        self.path.unlink(missing_ok=True)


def step_instructions(planned_task: str, n: int, first_step: int, segments: list[dict[str, Any]] | None) -> list[str]:
    """Per-step language: the segment's instruction, or (collect layout) the instruction of the
    labeled segment covering each step (the earliest-starting one where they overlap; "" where none)."""
    if segments is None:
        return [planned_task] * n
    out = [""] * n
    for seg in sorted(segments, key=lambda s: (s["first_frame"], s["last_frame"]), reverse=True):
        lo, hi = max(seg["first_frame"] - first_step, 0), min(seg["last_frame"] - first_step, n - 1)
        out[lo : hi + 1] = [seg["instruction"]] * max(hi - lo + 1, 0)
    return out


class RldsFormat:
    """`ltdata publish --format rlds` (ltdata.formats.base.Format).

    The registry holds an unbound instance; :meth:`bind` gives the configured one that travels
    (pickled) to the publish workers, whose sinks serialize episodes with the same spec."""

    name = "rlds"

    def __init__(self, config: RldsConfig | None = None, primary: str = "", store_root: Path | None = None):
        self.config = config or RldsConfig()
        self.primary = primary  # the store's primary camera: it becomes observation/rgb
        self.store_root = store_root  # where the sinks read imported step flags (not a setting: a path)

    def bind(self, pipeline: Pipeline, store: Store) -> RldsFormat:
        """A copy configured by the pipeline's [rlds] section and the store's primary camera."""
        rows = store.episodes().select(["primary_camera"]).to_pylist()
        check_jpeg_quality(pipeline.rlds.jpeg_quality)  # before any work starts, not in a worker
        check_dataset_name(pipeline.rlds.name, pipeline.rlds.version)
        return RldsFormat(pipeline.rlds, rows[0]["primary_camera"] if rows else "", store.root)

    def settings(self) -> dict[str, Any]:
        """What the serialized records depend on beyond the publish job (part of the publish fingerprints)."""
        return {"rlds": dataclasses.asdict(self.config), "primary": self.primary}

    def spec_for(self, width: int, height: int, cameras: tuple[str, ...], fps: float = 0.0) -> RldsSpec:
        cfg = self.config
        cams = (self.primary, *[c for c in cameras if c != self.primary]) if self.primary in cameras else cameras
        return RldsSpec(cfg.name, cfg.version, width, height, tuple(cams), float(fps), cfg.variant,
                        int(cfg.shard_size_mb * (1 << 20)), cfg.jpeg_quality)

    def spec(self, job: Job) -> RldsSpec:
        return self.spec_for(job.width, job.height, job.cameras, job.fps)

    def sinks(self, job: Job, work_dir: Path, episodes: tuple[PlannedEpisode, ...]) -> list[_RldsSink]:
        spec = self.spec(job)
        return [_RldsSink(spec, work_dir, p.key, self.store_root) for p in episodes]

    def is_dataset(self, path: Path) -> bool:
        try:
            find_dataset(path)
        except LtdataError:
            return False
        return True

    def published_keys(self, path: Path) -> set[str]:
        raise UsageError(f"{path}: --append is not supported for RLDS datasets; publish the store again (the "
                         "output does not depend on --workers, so a full re-publish gives the same shards)")

    def fingerprint(self, path: Path) -> str | None:
        return None  # an RLDS publish is always redone (its output does not depend on --workers)

    def summary(self, path: Path) -> dict[str, Any]:
        raise UsageError(f"{path}: an RLDS dataset is never reused as it is; publish the store again")

    def write(self, root: Path, job: Job, episodes: Iterator[PublishedEpisode], info: dict[str, Any],
              append_from: Path | None) -> dict[str, Any]:
        if append_from is not None:
            self.published_keys(append_from)
        spec = self.spec(job)
        writer = ShardWriter(root, spec)
        n_eps = n_steps = 0
        tasks: set[str] = set()
        for ep in episodes:
            art = ep.artifacts
            writer.add(art["split"], Path(art["pieces"]["record"]["path"]).read_bytes())
            n_eps += 1
            n_steps += art["steps"]
            tasks.update(art["tasks"])
        if n_eps == 0:
            return {"episodes": 0, "frames": 0, "tasks": 0, "splits": {}}
        keep = ("ltdata_fingerprint", "layout", "split_rule", "validation_share", "store", "text_cleaning")
        extra = {"ltdata": {k: info[k] for k in keep if k in info}}
        layout = info.get("layout", "")
        splits = writer.finish(f"Language-conditioned robot episodes published by ltdata ({layout} layout).", extra)
        return {"episodes": n_eps, "frames": n_steps, "tasks": len(tasks), "splits": splits}


def imported_flags(store: Store, p: PlannedEpisode) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The per-step reward and is_terminal an RLDS import kept for the episode's steps (None: not imported,
    or imported before ltdata kept them: the rule of ``step_flags`` applies)."""
    kept = store.episode_meta(p.source).get("rlds") or {}
    out = []
    for key in (IMPORTED_REWARD, IMPORTED_TERMINAL):
        values = kept.get(key)
        out.append(None if p.run != 0 or not isinstance(values, list) or len(values) <= p.last_step
                   else np.asarray(values[p.first_step : p.last_step + 1]))
    return out[0], out[1]


def _published_episode(ep: PublishedEpisode, frames: dict[str, list[bytes]], primary: str) -> RldsEpisode:
    p = ep.planned
    prov = p.provenance
    latency = json.loads(ep.sidecar.get("latency_s", "{}"))
    collect = "segments" in prov
    segments = prov.get("segments")
    segments = json.loads(segments) if isinstance(segments, str) else segments  # the publish stage's list (older: JSON)
    split = RLDS_SPLITS.get(p.split, p.split)
    meta = {"episode_id": p.key, "source_episode_id": p.source, "run": p.run, "first_step": p.first_step,
            "last_step": p.last_step, "split": split, "annotator": prov.get("annotator") or "",
            "segment_id": prov.get("segment_id") or "", "instruction_raw": prov.get("instruction_raw") or "",
            "latency_s": float(latency.get(primary, 0.0)),
            "segments": json.dumps(segments, sort_keys=True) if collect else ""}
    return RldsEpisode(split, frames, ep.vectors, step_instructions(p.task, ep.length, p.first_step, segments),
                       completed=not collect, metadata=meta)
