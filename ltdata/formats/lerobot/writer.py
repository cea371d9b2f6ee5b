"""LeRobot v3.0 writer: episodes in dataset order -> data, videos, meta/episodes, tasks, info, sidecar."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ...store import atomic_write_json
from .layout import (
    CODEBASE_VERSION,
    DATA_PATH,
    EPISODES_PATH,
    INFO_PATH,
    SIDECAR_DIR,
    TASKS_PATH,
    VIDEO_PATH,
    DatasetSpec,
    FilePosition,
    data_schema,
)
from .reader import read_episodes, read_info, read_tasks
from .stats import hist_stats, vector_stats
from .video import RollingVideo, VideoSpan


@dataclass
class EpisodeData:
    """One finished episode handed to the writer, in dataset order."""

    task: str
    length: int
    columns: dict[str, np.ndarray]  # non-default, non-video features: (length, d) float32
    videos: dict[str, VideoSpan]  # video key -> where its frames are encoded
    image_hists: dict[str, np.ndarray]  # video key -> (3, 256)
    sidecar: dict[str, Any] = field(default_factory=dict)


class _RollingParquet:
    """Row groups appended to data/... files, a new file once the size limit is passed."""

    def __init__(self, root: Path, template: str, schema: pa.Schema, limit_mb: float, chunks_size: int,
                 start: FilePosition):
        self.root, self.template, self.schema = root, template, schema
        self.limit = limit_mb * 1024 * 1024
        self.chunks_size = chunks_size
        self.pos = start
        self._writer: pq.ParquetWriter | None = None
        self._path: Path | None = None

    def write(self, table: pa.Table) -> tuple[int, int]:
        if self._writer is None or self._path.stat().st_size + table.nbytes > self.limit:
            self.close()
            self.pos.advance(self.chunks_size)
            self._path = self.root / self.template.format(chunk_index=self.pos.chunk, file_index=self.pos.file)
            self._path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(self._path, self.schema)
        self._writer.write_table(table, row_group_size=max(1, table.num_rows))
        return self.pos.chunk, self.pos.file

    def close(self) -> None:
        """Close the open file (if any); the next write opens a new one."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None


@dataclass
class ExistingState:
    """Where an existing dataset ends: writing continues after it (append)."""

    episodes: int = 0
    frames: int = 0
    tasks: dict[str, int] = field(default_factory=dict)
    data_pos: FilePosition = field(default_factory=FilePosition)
    episodes_pos: FilePosition = field(default_factory=FilePosition)
    video_pos: dict[str, FilePosition] = field(default_factory=dict)


class DatasetWriter:
    """Writes a LeRobot v3.0 dataset into `root` (a temporary folder the caller renames).

    Episodes arrive in dataset order through :meth:`add`; :meth:`close` writes tasks, stats,
    info and the ltdata sidecar. ``existing`` continues an appended dataset in new files.
    """

    def __init__(self, root: Path, spec: DatasetSpec, existing: ExistingState | None = None):
        self.root, self.spec = root, spec
        ex = existing or ExistingState()
        self.ep_index, self.frame_index = ex.episodes, ex.frames
        self.tasks = dict(ex.tasks)
        self._data = _RollingParquet(root, DATA_PATH, data_schema(spec), spec.data_files_size_in_mb, spec.chunks_size,
                                     ex.data_pos)
        self._videos = {k: RollingVideo(root, k, spec.fps, spec.video_files_size_in_mb, spec.chunks_size,
                                        ex.video_pos.get(k, FilePosition())) for k in spec.video_keys}
        self._episode_rows: list[dict[str, Any]] = []
        self._episodes_pos = ex.episodes_pos
        self.sidecar_rows: list[dict[str, Any]] = []

    def add(self, ep: EpisodeData) -> int:
        """Write one episode; returns its episode_index."""
        n = ep.length
        task_index = self.tasks.setdefault(ep.task, len(self.tasks))
        cols: dict[str, Any] = {}
        for key, ft in self.spec.features.items():
            if ft["dtype"] == "video":
                continue
            values = np.asarray(ep.columns[key], dtype=np.float32)
            cols[key] = values.reshape(n) if list(ft["shape"]) == [1] else values.reshape(n, -1)
        frame_index = np.arange(n, dtype=np.int64)
        cols["timestamp"] = (frame_index / self.spec.fps).astype(np.float32)
        cols["frame_index"] = frame_index
        cols["episode_index"] = np.full(n, self.ep_index, np.int64)
        cols["index"] = np.arange(self.frame_index, self.frame_index + n, dtype=np.int64)
        cols["task_index"] = np.full(n, task_index, np.int64)
        schema = self._data.schema
        arrays = []
        for f in schema:
            v = cols[f.name]
            if pa.types.is_fixed_size_list(f.type):
                flat = pa.array(v.ravel(), f.type.value_type)
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, f.type.list_size))
            else:
                arrays.append(pa.array(v, f.type))
        table = pa.Table.from_arrays(arrays, schema=schema)
        chunk, file = self._data.write(table)
        row: dict[str, Any] = {
            "episode_index": self.ep_index, "tasks": [ep.task], "length": n,
            "data/chunk_index": chunk, "data/file_index": file,
            "dataset_from_index": self.frame_index, "dataset_to_index": self.frame_index + n,
        }
        for key in self.spec.video_keys:
            vc, vf, t0, t1 = self._videos[key].add(ep.videos[key], n)
            row.update({f"videos/{key}/chunk_index": vc, f"videos/{key}/file_index": vf,
                        f"videos/{key}/from_timestamp": t0, f"videos/{key}/to_timestamp": t1})
        for key, stats in self._episode_stats(cols, ep).items():
            for name, value in stats.items():
                row[f"stats/{key}/{name}"] = np.asarray(value).tolist()
        self._episode_rows.append(row)
        self.sidecar_rows.append({"episode_index": self.ep_index, **ep.sidecar,
                                  "image_hists": json.dumps({k: h.tolist() for k, h in ep.image_hists.items()})})
        self.ep_index += 1
        self.frame_index += n
        return self.ep_index - 1

    def _episode_stats(self, cols: dict[str, np.ndarray], ep: EpisodeData) -> dict[str, dict[str, np.ndarray]]:
        out = {}
        for key in self.spec.all_features():
            if key in self.spec.video_keys:
                out[key] = hist_stats(ep.image_hists[key], ep.length)
            else:
                out[key] = vector_stats(cols[key])
        return out

    def close(self) -> None:
        """Finish the data/video files and write the episodes table; meta comes from :func:`write_meta`."""
        self._data.close()
        for v in self._videos.values():
            v.close()
        write_episode_rows(self.root, self._episode_rows, self.spec, self._episodes_pos)

    def abort(self) -> None:
        """Close every open file after a failure (e.g. a full disk), ignoring further errors: the folder
        is discarded, and an unclosed PyAV container would report its error again when collected."""
        for f in (self._data, *self._videos.values()):
            try:
                f.close()
            except Exception:  # noqa: BLE001 - the original error is the one that matters
                pass


def write_episode_rows(root: Path, rows: list[dict[str, Any]], spec: DatasetSpec, pos: FilePosition) -> None:
    """meta/episodes files after `pos`, a new file once the data size limit would be passed."""
    if not rows:
        return
    schema = _episodes_schema(rows)
    limit = spec.data_files_size_in_mb * 1024 * 1024
    groups: list[list[dict[str, Any]]] = []
    size = 0.0
    for row in rows:
        row_bytes = pa.Table.from_pylist([row]).nbytes
        if not groups or size + row_bytes > limit:
            groups.append([])
            size = 0.0
        groups[-1].append(row)
        size += row_bytes
    for group in groups:
        pos.advance(spec.chunks_size)
        table = pa.Table.from_pylist(
            [{**r, "meta/episodes/chunk_index": pos.chunk, "meta/episodes/file_index": pos.file} for r in group],
            schema=schema)
        path = root / EPISODES_PATH.format(chunk_index=pos.chunk, file_index=pos.file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)


def _episodes_schema(rows: list[dict[str, Any]]) -> pa.Schema:
    probe = {**rows[0], "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
    return pa.Table.from_pylist([probe]).schema


def write_tasks(root: Path, tasks: dict[str, int]) -> None:
    import pandas as pd

    ordered = sorted(tasks.items(), key=lambda kv: kv[1])
    df = pd.DataFrame({"task_index": np.array([i for _, i in ordered], np.int64)}, index=[t for t, _ in ordered])
    (root / TASKS_PATH).parent.mkdir(parents=True, exist_ok=True)
    df.to_parquet(root / TASKS_PATH)


def write_info(root: Path, spec: DatasetSpec, total_episodes: int, total_frames: int, total_tasks: int,
               splits: dict[str, str], extra: dict[str, Any] | None = None) -> None:
    """meta/info.json; `extra`: ltdata's keys beside LeRobot's (``text_cleaning``, which trainers read)."""
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": spec.robot_type,
        "total_episodes": total_episodes,
        "total_frames": total_frames,
        "total_tasks": total_tasks,
        "chunks_size": spec.chunks_size,
        "data_files_size_in_mb": spec.data_files_size_in_mb,
        "video_files_size_in_mb": spec.video_files_size_in_mb,
        "fps": spec.fps,
        "splits": splits,
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if spec.video_keys else None,
        "features": spec.all_features(),
        **(extra or {}),
    }
    atomic_write_json(root / INFO_PATH, info)


def write_sidecar(root: Path, rows: list[dict[str, Any]], info: dict[str, Any],
                  append_to: pa.Table | None = None) -> None:
    """meta/ltdata/episodes.parquet (provenance per episode) + meta/ltdata/info.json."""
    table = pa.Table.from_pylist(rows) if rows else None
    if append_to is not None:
        table = append_to if table is None else pa.concat_tables([append_to, table.cast(append_to.schema)])
    if table is not None:
        (root / SIDECAR_DIR).mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / SIDECAR_DIR / "episodes.parquet")
    atomic_write_json(root / SIDECAR_DIR / "info.json", info)


def existing_state(root: Path) -> ExistingState:
    """Counts and last file positions of a dataset, to append after it."""
    info = read_info(root)
    eps = read_episodes(root)
    st = ExistingState(episodes=int(info["total_episodes"]), frames=int(info["total_frames"]),
                       tasks={t: i for i, t in read_tasks(root).items()})

    def last(prefix: str) -> FilePosition:
        pairs = list(zip(eps.column(f"{prefix}/chunk_index").to_pylist(),
                         eps.column(f"{prefix}/file_index").to_pylist()))
        return FilePosition(*max(pairs))

    st.data_pos = last("data")
    st.episodes_pos = last("meta/episodes")
    for key, ft in info["features"].items():
        if ft["dtype"] == "video":
            st.video_pos[key] = last(f"videos/{key}")
    return st
