"""`ltdata validate`: what makes stock LeRobotDataset fail or mislead at load time, as a list of
violations (never an exception)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .layout import (
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_FEATURES,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    TIMESTAMP_TOLERANCE_S,
    VIDEO_PATH,
)
from .reader import read_tasks
from .video import iter_video_frames, video_frame_times


@dataclass(frozen=True)
class Violation:
    check: str
    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.check}: {self.where}: {self.message}"


def _is_int(value: Any, low: int = 0) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def _is_positive(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0


# Every key of info.json that stock LeRobotDataset (lerobot 0.4.x) reads, and what it must hold.
INFO_KEYS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "codebase_version": (f"the string {CODEBASE_VERSION!r}", lambda v: v == CODEBASE_VERSION),
    "robot_type": ("a string or null", lambda v: v is None or isinstance(v, str)),
    "total_episodes": ("an integer >= 0", _is_int),
    "total_frames": ("an integer >= 0", _is_int),
    "total_tasks": ("an integer >= 0", _is_int),
    "chunks_size": ("an integer >= 1", lambda v: _is_int(v, 1)),
    "data_files_size_in_mb": ("a number > 0", _is_positive),
    "video_files_size_in_mb": ("a number > 0", _is_positive),
    "fps": ("an integer >= 1", lambda v: _is_int(v, 1)),
    "splits": ("an object of \"start:stop\" ranges", lambda v: isinstance(v, dict)),
    "data_path": ("a path template string", lambda v: isinstance(v, str)),
    "video_path": ("a path template string (null without video features)", lambda v: v is None or isinstance(v, str)),
    "features": ("an object of feature descriptions", lambda v: isinstance(v, dict) and bool(v)),
}
EPISODE_COLUMNS = ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                   "dataset_from_index", "dataset_to_index")
VIDEO_COLUMNS = ("chunk_index", "file_index", "from_timestamp", "to_timestamp")
VISUAL_DTYPES = ("video", "image")


def validate(root: Path, *, decode: bool = False) -> list[Violation]:
    """Check a LeRobot v3.0 dataset for what makes LeRobotDataset fail or mislead at load time; never raises.

    info.json (every key stock LeRobot reads, feature descriptions), each parquet file readable,
    data columns against the features (presence, vector length, finite values), episode table
    columns, index contiguity, episode offsets, timestamps = frame_index / fps, video files present
    and their frame counts and PTS against episode spans, task table, stats shapes and finite
    values. ``decode`` also decodes every episode's first and last frame. A check that cannot run
    on input this broken is itself reported (check ``unchecked``) instead of raising.
    """
    root = Path(root)
    try:
        return _validate(root, decode)
    except Exception as exc:  # noqa: BLE001 - the last line of defence: a report, never a traceback
        return [Violation("unchecked", str(root),
                          f"validation stopped early on unexpected input: {type(exc).__name__}: {exc}")]


def _validate(root: Path, decode: bool) -> list[Violation]:
    info, bad = _load_info(root)
    if info is None:
        return bad
    bad += _check_info(info)
    feats = info.get("features")
    if not _is_int(info.get("fps"), 1) or not isinstance(feats, dict) or any(v.check == "features" for v in bad):
        return bad  # nothing below can be interpreted without fps and features
    data_parts, data_bad = _read_parts(root, "data")
    ep_parts, ep_bad = _read_parts(root, "meta/episodes")
    tasks, tasks_bad = _read_tasks_checked(root)
    bad += data_bad + ep_bad + tasks_bad
    bad += [v for rel, t in data_parts for v in _check_data_file(rel, t, feats)]
    if data_bad or ep_bad or tasks_bad or any(v.check in ("columns", "index") for v in bad):
        return bad + _validate_stats(root, feats)
    data = pa.concat_tables([t.select(list(DEFAULT_FEATURES)).cast(_default_schema()) for _, t in data_parts])
    eps, eps_bad = _episode_table(ep_parts, feats)
    bad += eps_bad
    if eps is None:
        return bad + _validate_stats(root, feats)
    bad += _check_totals(info, eps, data, tasks)
    bad += _check_rows(root, info, feats, eps, data, tasks, decode)
    return bad + _validate_stats(root, feats)


def _load_info(root: Path) -> tuple[dict[str, Any] | None, list[Violation]]:
    path = root / INFO_PATH
    if not path.is_file():
        return None, [Violation("layout", str(root), f"not a LeRobot dataset (no {INFO_PATH})")]
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        return None, [Violation("info", INFO_PATH, f"unreadable JSON: {exc}")]
    if not isinstance(info, dict):
        return None, [Violation("info", INFO_PATH, f"top level is {type(info).__name__}, not an object")]
    return info, []


def _check_info(info: dict[str, Any]) -> list[Violation]:
    bad = []
    for key, (want, ok) in INFO_KEYS.items():
        if key not in info:
            bad.append(Violation("info", INFO_PATH, f"required key {key!r} missing (LeRobot v3.0 requires it)"))
        elif not ok(info[key]):
            bad.append(Violation("info", INFO_PATH, f"{key} is {info[key]!r:.80}; must be {want}"))
    feats = info.get("features")
    if not isinstance(feats, dict):
        return bad
    for name in DEFAULT_FEATURES:
        if name not in feats:
            bad.append(Violation("features", INFO_PATH, f"default feature {name!r} missing"))
    for key, ft in feats.items():
        problem = _feature_problem(ft)
        if problem:
            bad.append(Violation("features", f"{INFO_PATH} {key}", problem))
    if any(isinstance(ft, dict) and ft.get("dtype") == "video" for ft in feats.values()) and not isinstance(
            info.get("video_path"), str):
        bad.append(Violation("info", INFO_PATH, "video features need a video_path template"))
    return bad


def _feature_problem(ft: Any) -> str | None:
    if not isinstance(ft, dict):
        return f"is {type(ft).__name__}, not a feature description"
    if not isinstance(ft.get("dtype"), str):
        return f"dtype {ft.get('dtype')!r} is not a string"
    shape = ft.get("shape")
    if not isinstance(shape, (list, tuple)) or not shape or not all(_is_int(d, 1) for d in shape):
        return f"shape {shape!r} is not a list of positive integers"
    if ft["dtype"] in VISUAL_DTYPES and len(shape) != 3:
        return f"a {ft['dtype']} feature has shape (height, width, channels), not {list(shape)}"
    return None


def _read_parts(root: Path, sub: str) -> tuple[list[tuple[str, pa.Table]], list[Violation]]:
    """Every chunk-*/file-*.parquet of `sub`, each read on its own so a garbled one is named."""
    paths = sorted((root / sub).glob("chunk-*/file-*.parquet"))
    if not paths:
        return [], [Violation("layout", sub, f"no {sub}/chunk-*/file-*.parquet files")]
    parts, bad = [], []
    for p in paths:
        rel = str(p.relative_to(root))
        try:
            parts.append((rel, pq.read_table(p)))
        except Exception as exc:  # noqa: BLE001 - pyarrow raises several types on a garbled file
            bad.append(Violation("layout", rel, f"unreadable parquet: {exc}"))
    return parts, bad


def _read_tasks_checked(root: Path) -> tuple[dict[int, str], list[Violation]]:
    if not (root / TASKS_PATH).is_file():
        return {}, [Violation("layout", TASKS_PATH, "missing")]
    try:
        return read_tasks(root), []
    except Exception as exc:  # noqa: BLE001 - pandas/pyarrow raise several types on a garbled file
        return {}, [Violation("layout", TASKS_PATH, f"unreadable: {exc}")]


def _default_schema() -> pa.Schema:
    return pa.schema([(name, pa.float32() if dtype == "float32" else pa.int64())
                      for name, dtype in DEFAULT_FEATURES.items()])


def _outer_lengths(col: pa.ChunkedArray) -> np.ndarray | None:
    """Values per frame of a list column (None for a scalar column)."""
    if pa.types.is_fixed_size_list(col.type):
        return np.full(len(col), col.type.list_size)
    if pa.types.is_list(col.type) or pa.types.is_large_list(col.type):
        return pc.list_value_length(col).to_numpy(zero_copy_only=False)
    return None


def _leaf_values(col: pa.ChunkedArray) -> pa.Array:
    arr = col.combine_chunks()
    while pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type) or pa.types.is_fixed_size_list(arr.type):
        arr = arr.flatten()
    return arr


def _check_data_file(rel: str, table: pa.Table, feats: dict[str, Any]) -> list[Violation]:
    """One data file's columns against info.json: present, as many values per frame as the shape says
    (stock LeRobotDataset fails on a mismatch), numeric, and finite (NaN/inf would poison training)."""
    bad = []
    for key, ft in feats.items():
        if ft["dtype"] in VISUAL_DTYPES:
            continue
        if key not in table.column_names:
            bad.append(Violation("columns", rel, f"feature {key!r} of info.json has no column"))
            continue
        col = table.column(key)
        lengths, shape = _outer_lengths(col), list(ft["shape"])
        want = shape[0] if shape != [1] else None
        if want is None and lengths is not None and np.any(lengths != 1):
            bad.append(Violation("shape", rel, f"{key}: a list per frame, info.json shape {shape}"))
        elif want is not None and (lengths is None or np.any(lengths != want)):
            got = "one value" if lengths is None else f"{int(lengths[np.argmax(lengths != want)])} values"
            bad.append(Violation("shape", rel, f"{key}: {got} per frame, info.json shape {shape}: "
                                               "stock LeRobotDataset cannot load it"))
        leaf = _leaf_values(col)
        if not (pa.types.is_integer(leaf.type) or pa.types.is_floating(leaf.type) or pa.types.is_boolean(leaf.type)):
            bad.append(Violation("columns", rel, f"{key}: values are {leaf.type}, not numbers (dtype {ft['dtype']})"))
            continue
        if leaf.null_count:
            bad.append(Violation("values", rel, f"{key}: {leaf.null_count} missing (null) value(s)"))
        if pa.types.is_floating(leaf.type):
            finite = pc.is_finite(leaf).fill_null(True).to_numpy(zero_copy_only=False)
            if not finite.all():
                first = leaf[int(np.argmin(finite))].as_py()
                bad.append(Violation("values", rel,
                                     f"{key}: {int((~finite).sum())} value(s) NaN or inf (first: {first})"))
    for name in DEFAULT_FEATURES:
        if name in table.column_names and not (pa.types.is_integer(table.column(name).type)
                                               or pa.types.is_floating(table.column(name).type)):
            bad.append(Violation("index", rel, f"{name} is {table.column(name).type}, not a number"))
    return bad


def _episode_table(parts: list[tuple[str, pa.Table]], feats: dict[str, Any]) -> tuple[pa.Table | None, list[Violation]]:
    """meta/episodes as one table, or None with the columns that stock LeRobot needs and this lacks."""
    need = list(EPISODE_COLUMNS) + [f"videos/{k}/{c}" for k, ft in feats.items() if ft["dtype"] == "video"
                                    for c in VIDEO_COLUMNS]
    bad = []
    for rel, table in parts:
        missing = [c for c in need if c not in table.column_names]
        if missing:
            bad.append(Violation("episodes", rel, f"missing column(s) {missing}"))
            continue
        nulls = [c for c in need if table.column(c).null_count]
        if nulls:
            bad.append(Violation("episodes", rel, f"null values in {nulls}"))
    if bad:
        return None, bad
    try:
        table = pa.concat_tables([t.select(need) for _, t in parts], promote_options="permissive")
        return table.sort_by("episode_index"), []
    except (pa.ArrowException, ValueError) as exc:
        return None, [Violation("episodes", "meta/episodes", f"files do not share one schema: {exc}")]


def _check_totals(info: dict[str, Any], eps: pa.Table, data: pa.Table, tasks: dict[int, str]) -> list[Violation]:
    bad = []
    n_eps, n_frames = eps.num_rows, data.num_rows
    if info.get("total_episodes") != n_eps:
        bad.append(Violation("info", INFO_PATH,
                             f"total_episodes {info.get('total_episodes')} but {n_eps} episode rows"))
    if info.get("total_frames") != n_frames:
        bad.append(Violation("info", INFO_PATH, f"total_frames {info.get('total_frames')} but {n_frames} data rows"))
    if info.get("total_tasks") != len(tasks):
        bad.append(Violation("tasks", TASKS_PATH, f"total_tasks {info.get('total_tasks')} but {len(tasks)} rows"))
    if sorted(tasks) != list(range(len(tasks))):
        bad.append(Violation("tasks", TASKS_PATH, "task_index values are not 0..n-1"))
    if eps.column("episode_index").to_pylist() != list(range(n_eps)):
        bad.append(Violation("episodes", "meta/episodes", "episode_index is not 0..n-1"))
    return bad


def _check_rows(root: Path, info: dict[str, Any], feats: dict[str, Any], eps: pa.Table, data: pa.Table,
                tasks: dict[int, str], decode: bool) -> list[Violation]:
    """Per episode: offsets, frame_index, timestamps, tasks, its data file and its video spans."""
    fps = info["fps"]
    n_frames = data.num_rows
    bad: list[Violation] = []
    index = data.column("index").to_numpy()
    order = np.argsort(index, kind="stable")
    if not np.array_equal(index[order], np.arange(n_frames)):
        return [Violation("index", "data", "global index is not contiguous 0..total_frames-1")]
    ep_col = data.column("episode_index").to_numpy()[order]
    fi_col = data.column("frame_index").to_numpy()[order]
    ts_col = data.column("timestamp").to_numpy()[order]
    task_col = data.column("task_index").to_numpy()[order]
    video_keys = [k for k, v in feats.items() if v["dtype"] == "video"]
    video_times: dict[Path, np.ndarray] = {}
    expected = 0
    for row in eps.to_pylist():
        e, n = row["episode_index"], row["length"]
        where = f"episode {e}"
        lo, hi = row["dataset_from_index"], row["dataset_to_index"]
        if lo != expected or hi - lo != n or not 0 <= lo <= hi <= n_frames:
            bad.append(Violation("offsets", where,
                                 f"dataset_from/to_index [{lo}, {hi}) but expected [{expected}, {expected + n})"))
        expected = hi
        sl = slice(max(0, min(lo, n_frames)), max(0, min(hi, n_frames)))
        if not np.all(ep_col[sl] == e):
            bad.append(Violation("offsets", where, "data rows in its index range belong to another episode"))
        if not np.array_equal(fi_col[sl], np.arange(n)):
            bad.append(Violation("frame_index", where, "frame_index is not 0..length-1"))
        want_ts = (np.arange(n) / fps).astype(np.float32)
        if fi_col[sl].size == n and np.max(np.abs(ts_col[sl] - want_ts), initial=0) > TIMESTAMP_TOLERANCE_S:
            k = int(np.argmax(np.abs(ts_col[sl] - want_ts)))
            bad.append(Violation("timestamp", where, f"frame {k}: timestamp {ts_col[sl][k]:.6f} != {k}/{fps}"))
        ep_tasks = {tasks.get(int(t)) for t in np.unique(task_col[sl])}
        if None in ep_tasks:
            bad.append(Violation("tasks", where, "task_index not in tasks.parquet"))
        elif not ep_tasks <= set(row["tasks"]):
            bad.append(Violation("tasks", where,
                                 f"data tasks {sorted(ep_tasks)} not in the episode's tasks {row['tasks']}"))
        data_file = root / DATA_PATH.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        if not data_file.exists():
            bad.append(Violation("layout", where, f"{data_file.relative_to(root)} missing"))
        for key in video_keys:
            bad += _check_video_span(root, key, row, n, fps, video_times, decode)
    for path, times in video_times.items():
        if times.size and np.any(np.diff(times) <= 0):
            bad.append(Violation("video", str(path.relative_to(root)), "PTS not strictly increasing"))
    if expected != n_frames:
        bad.append(Violation("offsets", "meta/episodes", f"episodes cover {expected} frames, data has {n_frames}"))
    return bad


def _check_video_span(root: Path, key: str, row: dict[str, Any], n: int, fps: int,
                      video_times: dict[Path, np.ndarray], decode: bool) -> list[Violation]:
    """One episode's span of one video: file present and readable, every frame within LeRobot's tolerance."""
    where = f"episode {row['episode_index']}"
    path = root / VIDEO_PATH.format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                    file_index=row[f"videos/{key}/file_index"])
    rel = str(path.relative_to(root))
    if not path.exists():
        return [Violation("video", where, f"{rel} missing (stock LeRobotDataset fails reading the episode)")]
    bad = []
    if path not in video_times:
        try:
            video_times[path] = video_frame_times(path)[0]
        except Exception as exc:  # noqa: BLE001 - PyAV raises many error types on broken files
            bad.append(Violation("video", rel, f"unreadable: {exc}"))
            video_times[path] = np.zeros(0)
    times = video_times[path]
    t0, t1 = row[f"videos/{key}/from_timestamp"], row[f"videos/{key}/to_timestamp"]
    if abs((t1 - t0) - n / fps) > TIMESTAMP_TOLERANCE_S:
        bad.append(Violation("video", f"{where} {key}", f"span {t1 - t0:.6f} s != length/fps {n / fps:.6f} s"))
    query = t0 + np.arange(n) / fps
    if times.size == 0:
        return bad + [Violation("video", f"{where} {key}", f"{rel} has no frames")]
    pos = np.clip(np.searchsorted(times, query), 1, times.size - 1) if times.size > 1 else np.zeros(n, int)
    if times.size > 1:
        near = np.minimum(np.abs(times[pos] - query), np.abs(times[pos - 1] - query))
    else:
        near = np.abs(times[0] - query)
    if np.any(near > TIMESTAMP_TOLERANCE_S):
        k = int(np.argmax(near > TIMESTAMP_TOLERANCE_S))
        bad.append(Violation("video", f"{where} {key}",
                             f"frame {k} at {query[k]:.6f} s has no video frame within {TIMESTAMP_TOLERANCE_S} s "
                             f"({rel} has {times.size} frames, last at {times[-1]:.6f} s): FrameTimestampError"))
    if decode and n:
        try:
            list(iter_video_frames(path, [float(query[0]), float(query[-1])]))
        except Exception as exc:  # noqa: BLE001 - PyAV raises many error types on broken files
            bad.append(Violation("video", f"{where} {key}", f"decode failed: {exc}"))
    return bad


def _validate_stats(root: Path, feats: dict[str, Any]) -> list[Violation]:
    """stats.json: per feature the stats LeRobot normalizes with, of the feature's shape, all finite."""
    path = root / STATS_PATH
    if not path.exists():
        return []  # optional in v3.0
    try:
        stats = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        return [Violation("stats", STATS_PATH, f"invalid JSON: {exc}")]
    if not isinstance(stats, dict):
        return [Violation("stats", STATS_PATH, f"top level is {type(stats).__name__}, not an object")]
    bad = []
    for key, ft in feats.items():
        if key not in stats:
            continue
        if not isinstance(stats[key], dict):
            bad.append(Violation("stats", f"{STATS_PATH} {key}", "not an object of stats"))
            continue
        want = (3, 1, 1) if ft["dtype"] in VISUAL_DTYPES else tuple(ft["shape"])
        for name in ("min", "max", "mean", "std"):
            if name not in stats[key]:
                bad.append(Violation("stats", f"{STATS_PATH} {key}", f"{name} missing"))
                continue
            try:
                value = np.asarray(stats[key][name], dtype=np.float64)
            except (TypeError, ValueError):
                bad.append(Violation("stats", f"{STATS_PATH} {key}", f"{name} is not an array of numbers"))
                continue
            if value.shape != want:
                bad.append(Violation("stats", f"{STATS_PATH} {key}",
                                     f"{name} has shape {value.shape}, feature wants {want}"))
            if not np.all(np.isfinite(value)):
                bad.append(Violation("stats", f"{STATS_PATH} {key}",
                                     f"{name} holds NaN or inf: {stats[key][name]!r:.80}"))
    for key in stats:
        if key not in feats:
            bad.append(Violation("stats", STATS_PATH, f"stats for unknown feature {key!r}"))
    return bad
