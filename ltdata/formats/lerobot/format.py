"""`ltdata publish --format lerobot`: the LeRobot v3.0 side of the publish stage (ltdata.formats.base).

Workers: episodes that share no step form a lane, and each lane and camera is one open encoder
(`VideoPiece`) with a forced keyframe at every episode start, so a store episode cut into many
overlapping segments needs only a few encoder starts. Parent: `DatasetWriter` remuxes each
episode's frames into the dataset's video files, writes data, meta and the ltdata sidecar.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from ... import schema
from ...errors import InputError
from ..base import EpisodeSink
from ..plan import Job, PlannedEpisode, PublishedEpisode
from .layout import SIDECAR_DIR, DatasetSpec, split_ranges_text, vector_feature, video_feature
from .reader import is_lerobot_dataset, read_info, read_sidecar, spec_from_info
from .stats import aggregate_stats, write_stats
from .video import VideoPiece, VideoSpan
from .writer import DatasetWriter, EpisodeData, ExistingState, existing_state, write_info, write_sidecar, write_tasks

if TYPE_CHECKING:
    from ...config import Pipeline
    from ...store import Store


def lanes(episodes: tuple[PlannedEpisode, ...]) -> list[int]:
    """Lane of each episode (plan order): episodes in one lane do not share a step, so their frames
    arrive one episode after the other and one encoder per lane and camera can take them all."""
    ends: list[tuple[int, int]] = []  # per lane: (run, last step) of its latest episode
    out = []
    for p in episodes:
        lane = next((i for i, end in enumerate(ends) if end < (p.run, p.first_step)), len(ends))
        if lane == len(ends):
            ends.append((p.run, p.last_step))
        else:
            ends[lane] = (p.run, p.last_step)
        out.append(lane)
    return out


class _Lane:
    """The open pieces (one per camera) of one lane, and where each of its episodes starts in them."""

    def __init__(self, job: Job, work_dir: Path, name: str):
        self.job, self.dir, self.name = job, work_dir, name
        self.pieces: dict[str, VideoPiece] = {}
        self.starts: dict[tuple[str, str], int] = {}  # (episode key, camera) -> first frame in the piece

    def add_frame(self, key: str, camera: str, rgb: np.ndarray) -> None:
        piece = self.pieces.get(camera)
        if piece is None:
            path = self.dir / camera / f"{self.name}.mp4"
            piece = self.pieces[camera] = VideoPiece(path, self.job.fps, self.job.width, self.job.height,
                                                        self.job.codec)
        if (key, camera) not in self.starts:  # the lane's episodes arrive one after the other
            self.starts[(key, camera)] = piece.start_episode()
        piece.add(rgb)

    def spans(self, key: str) -> dict[str, dict[str, Any]]:
        for piece in self.pieces.values():  # every frame is in by the time an episode finishes
            piece.close()
        return {cam: {"path": str(piece.path), "start": self.starts[(key, cam)]}
                for cam, piece in self.pieces.items() if (key, cam) in self.starts}

    def abort(self) -> None:
        for piece in self.pieces.values():
            try:
                piece.close()
            except Exception:  # the piece is deleted anyway
                pass
            piece.path.unlink(missing_ok=True)


class _LeRobotSink:
    def __init__(self, lane: _Lane, key: str):
        self.lane, self.key = lane, key

    def add_frame(self, camera: str, rgb: np.ndarray) -> None:
        self.lane.add_frame(self.key, camera, rgb)

    def finish(self, episode: PublishedEpisode) -> dict[str, Any]:
        return {"pieces": self.lane.spans(self.key)}

    def abort(self) -> None:
        self.lane.abort()


class LeRobotFormat:
    """LeRobot v3.0 (ltdata.formats.base.Format); configured by the [publish] section the job carries."""

    name = "lerobot"

    def bind(self, pipeline: Pipeline, store: Store) -> LeRobotFormat:
        return self  # everything it needs travels in the Job

    def settings(self) -> dict[str, Any]:
        return {}

    def sinks(self, job: Job, work_dir: Path, episodes: tuple[PlannedEpisode, ...]) -> list[EpisodeSink]:
        lane_of = lanes(episodes)
        shared = [_Lane(job, work_dir, f"lane{i:03d}") for i in range(max(lane_of, default=-1) + 1)]
        return [_LeRobotSink(shared[i], p.key) for i, p in zip(lane_of, episodes)]

    def is_dataset(self, path: Path) -> bool:
        return is_lerobot_dataset(path)

    def published_keys(self, path: Path) -> set[str]:
        side = read_sidecar(path)
        if side is None:
            raise InputError(f"{path}: has no ltdata sidecar ({SIDECAR_DIR}); --append only extends datasets "
                             "ltdata wrote")
        return set(side.column("key").to_pylist())

    def fingerprint(self, path: Path) -> str | None:
        try:
            info = json.loads((path / SIDECAR_DIR / "info.json").read_text())
        except (OSError, ValueError):
            return None
        return info.get("ltdata_fingerprint") if isinstance(info, dict) else None

    def summary(self, path: Path) -> dict[str, Any]:
        info = read_info(path)
        side = json.loads((path / SIDECAR_DIR / "info.json").read_text())
        return {"episodes": info["total_episodes"], "frames": info["total_frames"], "tasks": info["total_tasks"],
                "splits": {k: len(v) for k, v in side.get("splits", {}).items()}}

    def spec(self, job: Job) -> DatasetSpec:
        feats: dict[str, dict[str, Any]] = {}
        for cam in job.cameras:
            feats[schema.lerobot_image_key(cam)] = video_feature(job.height, job.width, job.fps, job.codec)
        for f in schema.VECTOR_FEATURES:
            feats[f.lerobot] = vector_feature(f.names)
        for col in job.extras:
            feats[schema.lerobot_extra_key(col)] = {"dtype": "float32", "shape": [1], "names": None}
        return DatasetSpec(job.fps, job.robot_type, feats, tuple(schema.lerobot_image_key(c) for c in job.cameras),
                           job.codec, job.chunks_size, job.data_files_size_in_mb, job.video_files_size_in_mb)

    def write(self, root: Path, job: Job, episodes: Iterator[PublishedEpisode], info: dict[str, Any],
              append_from: Path | None) -> dict[str, Any]:
        """Phases: continue the dataset being appended to (if any), add the episodes, write the meta files."""
        spec = self.spec(job)
        existing, old_side, splits = _continue(root, spec, append_from)
        writer = DatasetWriter(root, spec, existing)
        try:
            for ep in episodes:
                splits[ep.planned.split].append(writer.add(_episode_data(job, ep)))
            writer.close()
        except BaseException:
            writer.abort()
            raise
        if writer.ep_index == (existing.episodes if existing else 0):
            return {"episodes": 0, "frames": 0, "tasks": 0, "splits": {}}  # every episode was rejected
        write_tasks(root, writer.tasks)
        split_ranges = {k: split_ranges_text(v) for k, v in splits.items() if v}
        write_info(root, spec, writer.ep_index, writer.frame_index, len(writer.tasks), split_ranges,
                   {k: info[k] for k in ("text_cleaning",) if k in info})
        write_sidecar(root, writer.sidecar_rows, {**info, "splits": {k: v for k, v in splits.items() if v}}, old_side)
        write_stats(root, aggregate_stats(root, spec))
        return {"episodes": writer.ep_index, "frames": writer.frame_index, "tasks": len(writer.tasks),
                "splits": {k: len(v) for k, v in splits.items()}}


def _continue(root: Path, spec: DatasetSpec, append_from: Path | None
              ) -> tuple[ExistingState | None, pa.Table | None, dict[str, list[int]]]:
    """For --append: the old dataset linked into `root`, where it ends, its sidecar and its splits."""
    splits: dict[str, list[int]] = {"train": [], "validation": []}
    if append_from is None:
        return None, None, splits
    old_spec = spec_from_info(read_info(append_from))
    if old_spec.features != spec.features or old_spec.fps != spec.fps:
        raise InputError(f"{append_from}: its features/fps differ from this publish; cannot --append "
                         "(publish to a new folder, or use the same settings)")
    _link_copy(append_from, root)
    old_side = read_sidecar(root)
    for i, s in enumerate(old_side.column("split").to_pylist()):
        splits[s].append(i)
    return existing_state(root), old_side, splits


def _episode_data(job: Job, ep: PublishedEpisode) -> EpisodeData:
    """A published episode in LeRobot names, its frames where the workers encoded them."""
    cols = {f.lerobot: ep.vectors[f.store] for f in schema.VECTOR_FEATURES}
    cols.update({schema.lerobot_extra_key(c): ep.vectors[f"extra.{c}"] for c in job.extras})
    videos = {schema.lerobot_image_key(c): VideoSpan(Path(v["path"]), v["start"])
              for c, v in ep.artifacts["pieces"].items()}
    hists = {schema.lerobot_image_key(c): h for c, h in ep.image_hists.items()}
    return EpisodeData(ep.planned.task, ep.length, cols, videos, hists, ep.sidecar)


def _link_copy(src: Path, dst: Path) -> None:
    """Copy a dataset for appending: data and videos hard-linked (never rewritten), meta copied."""
    for path in sorted(src.rglob("*")):
        if not path.is_file():
            continue
        rel = path.relative_to(src)
        target = dst / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        if rel.parts[0] in ("data", "videos"):
            try:
                os.link(path, target)
                continue
            except OSError:
                pass
        shutil.copy2(path, target)
