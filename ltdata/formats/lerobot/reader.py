"""LeRobot v3.0 reader: the one place that parses a dataset's files (ltdata.load, the training
loader, validate's helpers, merge and --append read through it).

Bad input is an InputError that names the file: a missing or garbled info.json, a file or column
the format requires, a codebase version other than v3.0.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from ...errors import InputError
from ..plan import VideoCodec
from .layout import (
    CODEBASE_VERSION,
    DEFAULT_FEATURES,
    INFO_PATH,
    SIDECAR_DIR,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_PATH,
    DatasetSpec,
)


def is_lerobot_dataset(path: Path) -> bool:
    info = Path(path) / INFO_PATH
    if not info.is_file():
        return False
    try:
        return json.loads(info.read_text()).get("codebase_version") == CODEBASE_VERSION
    except (OSError, json.JSONDecodeError):
        return False


def read_info(root: Path) -> dict[str, Any]:
    path = Path(root) / INFO_PATH
    if not path.is_file():
        raise InputError(f"{root}: not a LeRobot v3.0 dataset (no {INFO_PATH})")
    info = _json_object(path)
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise InputError(f"{path}: codebase_version {info.get('codebase_version')!r}; ltdata reads {CODEBASE_VERSION}")
    return info


def _json_object(path: Path) -> dict[str, Any]:
    try:
        value = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise InputError(f"{path}: invalid JSON: {exc}") from None
    if not isinstance(value, dict):
        raise InputError(f"{path}: top level is {type(value).__name__}, not an object")
    return value


def _read_dir(root: Path, sub: str, columns: list[str] | None = None, what: str = "column") -> pa.Table:
    """Every chunk-*/file-*.parquet of `sub` (only `columns`, each of which every file must have)."""
    paths = sorted((Path(root) / sub).glob("chunk-*/file-*.parquet"))
    if not paths:
        raise InputError(f"{root}: no {sub}/chunk-*/file-*.parquet files")
    parts = []
    for p in paths:
        if columns is not None:
            missing = [c for c in columns if c not in pq.read_schema(p).names]
            if missing:
                raise InputError(f"{p}: missing {what}(s) {missing}")
        parts.append(pq.read_table(p, columns=columns))
    return pa.concat_tables(parts, promote_options="default")


def read_episodes(root: Path, columns: list[str] | None = None) -> pa.Table:
    """meta/episodes, sorted by episode_index."""
    if columns is not None and "episode_index" not in columns:
        columns = ["episode_index", *columns]
    return _read_dir(root, "meta/episodes", columns, "episode column").sort_by("episode_index")


def read_data(root: Path, columns: list[str] | None = None) -> pa.Table:
    """data/, in file order (rows are not sorted by `index`)."""
    return _read_dir(root, "data", columns)


def read_tasks(root: Path) -> dict[int, str]:
    """task_index -> task (the instruction), from the index LeRobot writes tasks.parquet with."""
    import pandas as pd

    path = Path(root) / TASKS_PATH
    if not path.is_file():
        raise InputError(f"{path}: missing; the instructions (tasks) are needed")
    df = pd.read_parquet(path)
    return {int(i): str(t) for t, i in zip(df.index, df["task_index"])}


def read_stats(root: Path, why: str = "") -> dict[str, Any]:
    """meta/stats.json (optional in v3.0; `why` says who needs it when it is missing)."""
    path = Path(root) / STATS_PATH
    if not path.is_file():
        raise InputError(f"{path}: missing" + (f"; {why}" if why else ""))
    return _json_object(path)


def read_sidecar(root: Path) -> pa.Table | None:
    path = Path(root) / SIDECAR_DIR / "episodes.parquet"
    return pq.read_table(path) if path.exists() else None


def spec_from_info(info: dict[str, Any], codec: VideoCodec | None = None) -> DatasetSpec:
    feats = {k: v for k, v in info["features"].items() if k not in DEFAULT_FEATURES}
    return DatasetSpec(
        fps=int(info["fps"]), robot_type=info.get("robot_type") or "", features=feats,
        video_keys=tuple(k for k, v in feats.items() if v["dtype"] == "video"), codec=codec or VideoCodec(),
        chunks_size=int(info["chunks_size"]), data_files_size_in_mb=info["data_files_size_in_mb"],
        video_files_size_in_mb=info["video_files_size_in_mb"],
    )


class DatasetReader:
    """One LeRobot v3.0 dataset on disk: info.json read and checked once, the other files on demand."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.info = read_info(self.root)

    @property
    def fps(self) -> int:
        return self.info["fps"]

    @property
    def features(self) -> dict[str, dict[str, Any]]:
        return self.info.get("features") or {}

    def episodes(self, columns: list[str] | None = None) -> pa.Table:
        return read_episodes(self.root, columns)

    def data(self, columns: list[str] | None = None) -> pa.Table:
        return read_data(self.root, columns)

    def tasks(self) -> dict[int, str]:
        return read_tasks(self.root)

    def stats(self, why: str = "") -> dict[str, Any]:
        return read_stats(self.root, why)

    def video_file(self, key: str, episode: dict[str, Any]) -> Path:
        """The video file holding `episode` (a meta/episodes row) of video feature `key`."""
        template = self.info.get("video_path") or VIDEO_PATH
        return self.root / template.format(video_key=key, chunk_index=episode[f"videos/{key}/chunk_index"],
                                           file_index=episode[f"videos/{key}/file_index"])
