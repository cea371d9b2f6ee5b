"""LeRobot dataset v3.0 on disk: writer, reader helpers, validator and merge.

Written from the format as stock ``LeRobotDataset`` (lerobot 0.4.x) reads it::

    meta/info.json  meta/stats.json  meta/tasks.parquet
    meta/episodes/chunk-XXX/file-YYY.parquet     one row per episode (offsets, video spans, stats)
    data/chunk-XXX/file-YYY.parquet              one row group per episode
    videos/<key>/chunk-XXX/file-YYY.mp4          episodes back to back, constant frame rate
    meta/ltdata/...                              ltdata's sidecar (stock LeRobot never looks there)

Episodes are encoded in pieces (``VideoPiece``, in worker processes): one mp4 holds one or
more episodes back to back, each starting on a forced keyframe, so one encoder serves many
episodes. The parent remuxes each episode's packets into the rollover files without
re-encoding (``DatasetWriter``), so frame k of an episode sits exactly at
``from_timestamp + k / fps``.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..errors import InputError, LtdataError
from ..ids import check_id
from ..store import atomic_write_json

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
SIDECAR_DIR = "meta/ltdata"
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
TIMESTAMP_TOLERANCE_S = 1e-4  # what LeRobotDataset accepts between a query and a decoded frame
# Always-present features: name -> dtype.
DEFAULT_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                    "index": "int64", "task_index": "int64"}
ENCODERS = {"libsvtav1": "libsvtav1", "h264": "libx264", "hevc": "libx265"}


# ---------------------------------------------------------------------------- codec settings


@dataclass(frozen=True)
class VideoCodec:
    """Encoder settings; defaults are LeRobot's (libsvtav1, yuv420p, g=2, crf=30, preset 12)."""

    codec: str = "libsvtav1"
    crf: int = 30
    g: int = 2
    preset: str = ""  # "" = the codec's LeRobot default (svt-av1: 12; x264/x265: their own)
    pix_fmt: str = "yuv420p"

    @property
    def encoder(self) -> str:
        if self.codec not in ENCODERS:
            raise LtdataError(f"video codec {self.codec!r} not supported; choose one of {sorted(ENCODERS)}")
        return ENCODERS[self.codec]

    def options(self) -> dict[str, str]:
        opts = {"g": str(self.g), "crf": str(self.crf)}
        if self.codec == "libsvtav1":
            opts["preset"] = self.preset or "12"
        else:
            opts["bf"] = "0"  # no B-frames: pts == dts, so pieces concatenate with monotonic dts
            if self.preset:
                opts["preset"] = self.preset
        return opts


def open_encoder(path: Path, fps: int, width: int, height: int, codec: VideoCodec):
    """An mp4 container + stream set up for constant-rate frames (pts = frame number)."""
    import av

    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole config at info level
    container = av.open(str(path), "w")
    stream = container.add_stream(codec.encoder, rate=fps, options=codec.options())
    stream.width, stream.height, stream.pix_fmt = width, height, codec.pix_fmt
    stream.codec_context.time_base = Fraction(1, fps)
    return container, stream


class VideoPiece:
    """Episodes of one camera encoded back to back into one mp4 (worker side).

    `start_episode` makes the next frame a keyframe and returns its frame number, so each episode
    can be cut out by packets alone (`VideoSpan`). An encoder start costs ~10 ms (SVT-AV1), as much
    as encoding a few frames, and most episodes are a few dozen frames long."""

    def __init__(self, path: Path, fps: int, width: int, height: int, codec: VideoCodec):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._container, self._stream = open_encoder(path, fps, width, height, codec)
        self.n = 0
        self._key_next = True
        self.closed = False

    def start_episode(self) -> int:
        self._key_next = True
        return self.n

    def add(self, rgb: np.ndarray) -> None:
        import av

        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        frame.pts = self.n
        if self._key_next:
            frame.pict_type = av.video.frame.PictureType.I
            self._key_next = False
        self.n += 1
        for packet in self._stream.encode(frame):
            self._container.mux(packet)

    def close(self) -> int:
        if not self.closed:
            self.closed = True
            try:
                for packet in self._stream.encode():
                    self._container.mux(packet)
            finally:  # also after a failed flush (a full disk): never leave the container to the garbage collector
                self._container.close()
        return self.n


@dataclass(frozen=True)
class VideoSpan:
    """Frames start..start+length-1 of an encoded piece: one episode of one camera."""

    path: Path
    start: int = 0


# ---------------------------------------------------------------------------- stats


def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """min/max/mean/std/count/quantiles per dimension of an (n, d) array (float64 maths, exact)."""
    v = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    out = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0), "count": np.array([len(v)])}
    out.update(zip(QUANTILES, _quantiles(v, tuple(QUANTILES.values()))))
    return out


def _quantiles(v: np.ndarray, qs: tuple[float, ...]) -> np.ndarray:
    """np.quantile's default (linear) rule along axis 0 from one sort: np.quantile itself costs
    ~0.1 ms per call, which adds up over thousands of short episodes."""
    srt = np.sort(v, axis=0)
    pos = np.asarray(qs) * (len(v) - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, len(v) - 1)
    frac = (pos - lo)[:, None]
    return srt[lo] + (srt[hi] - srt[lo]) * frac


def image_hist(rgb: np.ndarray) -> np.ndarray:
    """(3, 256) per-channel value counts of one HxWx3 uint8 frame."""
    planar = np.ascontiguousarray(rgb.reshape(-1, 3).T)  # bincount runs faster on contiguous rows
    return np.stack([np.bincount(planar[c], minlength=256) for c in range(3)]).astype(np.int64)


def hist_stats(hist: np.ndarray, n_frames: int) -> dict[str, np.ndarray]:
    """Image stats per channel in [0, 1], shape (3, 1, 1), from exact value counts.

    Mean and std are exact over every pixel; quantiles are the lower inverse CDF of the counts.
    """
    values = np.arange(256, dtype=np.float64) / 255.0
    total = hist.sum(1, keepdims=True).astype(np.float64)
    mean = (hist * values).sum(1) / total[:, 0]
    var = (hist * (values[None, :] - mean[:, None]) ** 2).sum(1) / total[:, 0]
    cdf = np.cumsum(hist, 1) / total
    out = {
        "min": values[np.argmax(hist > 0, 1)],
        "max": values[255 - np.argmax(hist[:, ::-1] > 0, 1)],
        "mean": mean,
        "std": np.sqrt(var),
    }
    for name, q in QUANTILES.items():
        out[name] = values[np.argmax(cdf >= q - 1e-12, 1)]
    out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([n_frames])
    return out


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


# ---------------------------------------------------------------------------- dataset description


@dataclass(frozen=True)
class DatasetSpec:
    """What a dataset holds: rate, robot, features (LeRobot feature dicts) and file limits."""

    fps: int
    robot_type: str
    features: dict[str, dict[str, Any]]  # without the default features
    video_keys: tuple[str, ...]
    codec: VideoCodec = VideoCodec()
    chunks_size: int = 1000
    data_files_size_in_mb: float = 100
    video_files_size_in_mb: float = 200

    def all_features(self) -> dict[str, dict[str, Any]]:
        feats = dict(self.features)
        for name, dtype in DEFAULT_FEATURES.items():
            feats[name] = {"dtype": dtype, "shape": [1], "names": None}
        return feats


def video_feature(height: int, width: int, fps: int, codec: VideoCodec) -> dict[str, Any]:
    return {
        "dtype": "video",
        "shape": [height, width, 3],
        "names": ["height", "width", "channels"],
        "info": {"video.height": height, "video.width": width, "video.codec": _codec_name(codec),
                 "video.pix_fmt": codec.pix_fmt, "video.is_depth_map": False, "video.fps": fps,
                 "video.channels": 3, "has_audio": False},
    }


def _codec_name(codec: VideoCodec) -> str:
    return {"libsvtav1": "av1", "h264": "h264", "hevc": "hevc"}[codec.codec]


def vector_feature(names: tuple[str, ...]) -> dict[str, Any]:
    return {"dtype": "float32", "shape": [len(names)], "names": list(names)}


def _hf_metadata(features: dict[str, dict[str, Any]]) -> bytes:
    """The `huggingface` schema metadata `datasets` writes, so its readers type columns the same way."""
    hf = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        value = {"dtype": ft["dtype"], "_type": "Value"}
        hf[key] = value if list(ft["shape"]) == [1] else {"feature": value, "length": ft["shape"][0], "_type": "List"}
    return json.dumps({"info": {"features": hf}}).encode()


def data_schema(spec: DatasetSpec) -> pa.Schema:
    fields = []
    feats = spec.all_features()
    for key, ft in feats.items():
        if ft["dtype"] == "video":
            continue
        tp = pa.float32() if ft["dtype"] == "float32" else pa.int64()
        fields.append(pa.field(key, tp if list(ft["shape"]) == [1] else pa.list_(tp, ft["shape"][0])))
    return pa.schema(fields, metadata={b"huggingface": _hf_metadata(feats)})


# ---------------------------------------------------------------------------- writing


@dataclass
class EpisodeData:
    """One finished episode handed to the writer, in dataset order."""

    task: str
    length: int
    columns: dict[str, np.ndarray]  # non-default, non-video features: (length, d) float32
    videos: dict[str, VideoSpan]  # video key -> where its frames are encoded
    image_hists: dict[str, np.ndarray]  # video key -> (3, 256)
    sidecar: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Position:
    chunk: int = 0
    file: int = -1  # -1: no file opened yet

    def advance(self, chunks_size: int) -> None:
        self.file += 1
        if self.file >= chunks_size:
            self.chunk, self.file = self.chunk + 1, 0


class _RollingParquet:
    """Row groups appended to data/... files, a new file once the size limit is passed."""

    def __init__(self, root: Path, template: str, schema: pa.Schema, limit_mb: float, chunks_size: int, start: _Position):
        self.root, self.template, self.schema = root, template, schema
        self.limit = limit_mb * 1024 * 1024
        self.chunks_size = chunks_size
        self.pos = start
        self._writer: pq.ParquetWriter | None = None
        self._path: Path | None = None

    def write(self, table: pa.Table) -> tuple[int, int]:
        if self._writer is None or self._path.stat().st_size + table.nbytes > self.limit:
            self._close()
            self.pos.advance(self.chunks_size)
            self._path = self.root / self.template.format(chunk_index=self.pos.chunk, file_index=self.pos.file)
            self._path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(self._path, self.schema)
        self._writer.write_table(table, row_group_size=max(1, table.num_rows))
        return self.pos.chunk, self.pos.file

    def _close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def close(self) -> None:
        self._close()


class _RollingVideo:
    """Episode pieces remuxed back to back into videos/<key>/... files (no re-encoding)."""

    def __init__(self, root: Path, key: str, fps: int, limit_mb: float, chunks_size: int, start: _Position):
        self.root, self.key, self.fps = root, key, fps
        self.limit = limit_mb * 1024 * 1024
        self.chunks_size = chunks_size
        self.pos = start
        self._out = None
        self._stream = None
        self._bytes = 0
        self._frames = 0

    def add(self, span: VideoSpan, length: int) -> tuple[int, int, float, float]:
        import av

        piece = span.path
        with av.open(str(piece)) as src:
            sstream = src.streams.video[0]
            tb = sstream.time_base
            ticks = Fraction(1, self.fps) / tb
            if ticks.denominator != 1:
                raise LtdataError(f"{piece}: time base {tb} cannot carry {self.fps} fps frames exactly")
            ticks = int(ticks)
            first, stop = span.start * ticks, (span.start + length) * ticks
            if first:
                src.seek(first, stream=sstream, backward=True, any_frame=False)
            packets = []
            for packet in src.demux(sstream):
                if packet.dts is None or packet.pts < first:
                    continue
                if packet.pts >= stop:
                    break
                if not packets and (packet.pts != first or not packet.is_keyframe):
                    raise LtdataError(f"{piece}: frame {span.start} is not a keyframe at the start of an episode")
                packets.append(packet)
            if len(packets) != length:
                raise LtdataError(f"{piece}: {len(packets)} encoded frames for an episode of {length}")
            size = sum(pk.size for pk in packets)
            if self._out is None or self._bytes + size > self.limit:
                self._close()
                self.pos.advance(self.chunks_size)
                path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.pos.chunk, file_index=self.pos.file)
                path.parent.mkdir(parents=True, exist_ok=True)
                self._out = av.open(str(path), "w", options={"movflags": "faststart"})
                self._stream = self._out.add_stream_from_template(sstream, opaque=True)
                self._stream.time_base = sstream.time_base
                self._bytes = self._frames = 0
            if tb != self._stream.time_base:
                raise LtdataError(f"{piece}: time base {tb} differs from the open video file's {self._stream.time_base}")
            shift = self._frames * ticks - first
            for packet in packets:
                packet.pts += shift
                packet.dts += shift
                packet.duration = ticks
                packet.stream = self._stream
                self._out.mux(packet)
        start = self._frames / self.fps
        self._frames += length
        self._bytes += size
        return self.pos.chunk, self.pos.file, start, self._frames / self.fps

    def _close(self) -> None:
        if self._out is not None:
            self._out.close()
            self._out = None

    def close(self) -> None:
        self._close()


@dataclass
class ExistingState:
    """Where an existing dataset ends: writing continues after it (append)."""

    episodes: int = 0
    frames: int = 0
    tasks: dict[str, int] = field(default_factory=dict)
    data_pos: _Position = field(default_factory=_Position)
    episodes_pos: _Position = field(default_factory=_Position)
    video_pos: dict[str, _Position] = field(default_factory=dict)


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
        self._data = _RollingParquet(root, DATA_PATH, data_schema(spec), spec.data_files_size_in_mb, spec.chunks_size, ex.data_pos)
        self._videos = {k: _RollingVideo(root, k, spec.fps, spec.video_files_size_in_mb, spec.chunks_size,
                                         ex.video_pos.get(k, _Position())) for k in spec.video_keys}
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
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(v.ravel(), f.type.value_type), f.type.list_size))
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


def write_episode_rows(root: Path, rows: list[dict[str, Any]], spec: DatasetSpec, pos: _Position) -> None:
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
            [{**r, "meta/episodes/chunk_index": pos.chunk, "meta/episodes/file_index": pos.file} for r in group], schema=schema)
        path = root / EPISODES_PATH.format(chunk_index=pos.chunk, file_index=pos.file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)


def _episodes_schema(rows: list[dict[str, Any]]) -> pa.Schema:
    probe = {**rows[0], "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
    return pa.Table.from_pylist([probe]).schema


# ---------------------------------------------------------------------------- meta files


def write_tasks(root: Path, tasks: dict[str, int]) -> None:
    import pandas as pd

    ordered = sorted(tasks.items(), key=lambda kv: kv[1])
    df = pd.DataFrame({"task_index": np.array([i for _, i in ordered], np.int64)}, index=[t for t, _ in ordered])
    (root / TASKS_PATH).parent.mkdir(parents=True, exist_ok=True)
    df.to_parquet(root / TASKS_PATH)


def write_info(root: Path, spec: DatasetSpec, total_episodes: int, total_frames: int, total_tasks: int,
               splits: dict[str, str]) -> None:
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
    }
    atomic_write_json(root / INFO_PATH, info)


def aggregate_stats(root: Path, spec: DatasetSpec) -> dict[str, dict[str, np.ndarray]]:
    """Dataset stats: exact for every non-video feature (read back from data/); images from the
    summed value counts in the sidecar when every episode has them, else count-weighted."""
    data = read_data(root)
    out: dict[str, dict[str, np.ndarray]] = {}
    for key, ft in spec.all_features().items():
        if ft["dtype"] == "video":
            continue
        col = data.column(key)
        values = np.stack(col.to_numpy(zero_copy_only=False)) if pa.types.is_fixed_size_list(col.type) else col.to_numpy()
        out[key] = vector_stats(values.reshape(len(values), -1))
    side = read_sidecar(root)
    eps = read_episodes(root)
    for key in spec.video_keys:
        hists = [json.loads(h).get(key) for h in side.column("image_hists").to_pylist()] if side is not None else []
        if side is not None and len(hists) == eps.num_rows and all(h is not None for h in hists):
            out[key] = hist_stats(np.sum([np.asarray(h) for h in hists], 0), int(data.num_rows))
        else:
            out[key] = _weighted_image_stats(eps, key)
    return out


def _weighted_image_stats(eps: pa.Table, key: str) -> dict[str, np.ndarray]:
    """Per-episode image stats combined (exact mean/std; quantiles count-weighted averages)."""
    counts = np.array([c[0] for c in eps.column(f"stats/{key}/count").to_pylist()], np.float64)
    get = {s: np.array(eps.column(f"stats/{key}/{s}").to_pylist(), np.float64) for s in ("min", "max", "mean", "std", *QUANTILES)}
    w = counts[:, None, None, None] / counts.sum()
    mean = (get["mean"] * w).sum(0)
    var = ((get["std"] ** 2 + (get["mean"] - mean) ** 2) * w).sum(0)
    out = {"min": get["min"].min(0), "max": get["max"].max(0), "mean": mean, "std": np.sqrt(var),
           "count": np.array([int(counts.sum())])}
    for q in QUANTILES:
        out[q] = (get[q] * w).sum(0)
    return out


def write_stats(root: Path, stats: dict[str, dict[str, np.ndarray]]) -> None:
    """meta/stats.json; refuses NaN/inf (JSON would carry them as NaN/Infinity, and loaders normalize with them)."""
    for key, d in stats.items():
        for name, value in d.items():
            if not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
                raise InputError(f"{root}: {key} {name} is not finite ({np.asarray(value).tolist()!r:.80}); "
                                 "the data holds NaN or inf values")
    atomic_write_json(root / STATS_PATH, _jsonable(stats))


def write_sidecar(root: Path, rows: list[dict[str, Any]], info: dict[str, Any], append_to: pa.Table | None = None) -> None:
    """meta/ltdata/episodes.parquet (provenance per episode) + meta/ltdata/info.json."""
    table = pa.Table.from_pylist(rows) if rows else None
    if append_to is not None:
        table = append_to if table is None else pa.concat_tables([append_to, table.cast(append_to.schema)])
    if table is not None:
        (root / SIDECAR_DIR).mkdir(parents=True, exist_ok=True)
        pq.write_table(table, root / SIDECAR_DIR / "episodes.parquet")
    atomic_write_json(root / SIDECAR_DIR / "info.json", info)


# ---------------------------------------------------------------------------- reading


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
        raise LtdataError(f"{root}: not a LeRobot dataset (no {INFO_PATH})")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise LtdataError(f"{path}: invalid JSON: {exc}") from None
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise LtdataError(f"{path}: codebase_version {info.get('codebase_version')!r}; ltdata reads {CODEBASE_VERSION}")
    return info


def _read_dir(root: Path, sub: str) -> pa.Table:
    paths = sorted((Path(root) / sub).glob("chunk-*/file-*.parquet"))
    if not paths:
        raise LtdataError(f"{root}: no {sub}/chunk-*/file-*.parquet files")
    return pa.concat_tables([pq.read_table(p) for p in paths], promote_options="default")


def read_episodes(root: Path) -> pa.Table:
    return _read_dir(root, "meta/episodes").sort_by("episode_index")


def read_data(root: Path) -> pa.Table:
    return _read_dir(root, "data")


def read_tasks(root: Path) -> dict[int, str]:
    import pandas as pd

    df = pd.read_parquet(Path(root) / TASKS_PATH)
    return {int(i): str(t) for t, i in zip(df.index, df["task_index"])}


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


def existing_state(root: Path) -> ExistingState:
    """Counts and last file positions of a dataset, to append after it."""
    info = read_info(root)
    eps = read_episodes(root)
    st = ExistingState(episodes=int(info["total_episodes"]), frames=int(info["total_frames"]),
                       tasks={t: i for i, t in read_tasks(root).items()})

    def last(prefix: str) -> _Position:
        pairs = list(zip(eps.column(f"{prefix}/chunk_index").to_pylist(), eps.column(f"{prefix}/file_index").to_pylist()))
        return _Position(*max(pairs))

    st.data_pos = last("data")
    st.episodes_pos = last("meta/episodes")
    for key, ft in info["features"].items():
        if ft["dtype"] == "video":
            st.video_pos[key] = last(f"videos/{key}")
    return st


def video_frame_times(path: Path) -> tuple[np.ndarray, Fraction]:
    """Presentation times (s) of every packet of a video, sorted, without decoding."""
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        pts = sorted(p.pts for p in c.demux(s) if p.pts is not None and p.size)
        tb = s.time_base
    return np.asarray([float(p * tb) for p in pts]), tb


def iter_video_frames(path: Path, timestamps: list[float]) -> Iterator[np.ndarray]:
    """Decode the frames at the given times (seconds, ascending) of one dataset video, as RGB."""
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        want = iter(timestamps)
        t = next(want, None)
        if t is None:
            return
        c.seek(int(t / s.time_base), stream=s, backward=True)
        for frame in c.decode(s):
            ft = float(frame.pts * s.time_base)
            while t is not None and ft >= t - TIMESTAMP_TOLERANCE_S:
                if abs(ft - t) > TIMESTAMP_TOLERANCE_S:
                    raise LtdataError(f"{path}: no frame at {t:.6f} s (nearest {ft:.6f} s)")
                yield frame.to_ndarray(format="rgb24")
                t = next(want, None)
            if t is None:
                return
        raise LtdataError(f"{path}: video ends before {t:.6f} s")


# ---------------------------------------------------------------------------- validation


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
            bad.append(Violation("offsets", where, f"dataset_from/to_index [{lo}, {hi}) but expected [{expected}, {expected + n})"))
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
            bad.append(Violation("tasks", where, f"data tasks {sorted(ep_tasks)} not in the episode's tasks {row['tasks']}"))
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


# ---------------------------------------------------------------------------- merge


def merge(sources: list[Path], out_root: Path) -> dict[str, Any]:
    """Concatenate datasets with identical features and fps into `out_root` (a fresh folder).

    Every input is validated first (``validate``): a broken one is refused with its violations, never
    half-merged. Files are copied whole (episodes stay in their video files, so timestamps stay
    valid); only indices move: episode_index, index and task_index in data/, offsets and file
    positions in meta/episodes. Stats are recomputed; the ltdata sidecar is concatenated where every
    input has one.
    """
    for src in sources:
        problems = validate(src)
        if problems:
            more = f" (and {len(problems) - 1} more; see `ltdata validate {src}`)" if len(problems) > 1 else ""
            raise InputError(f"{src}: not a valid LeRobot v3.0 dataset, cannot merge it: {problems[0]}{more}")
    infos = [read_info(p) for p in sources]
    first = infos[0]
    for key, ft in first["features"].items():
        if ft["dtype"] == "video":  # video keys become folder names of the merged dataset
            try:
                check_id(key, "video feature")
            except LtdataError as exc:
                raise InputError(f"{sources[0]}: {exc}") from None
    for p, info in zip(sources[1:], infos[1:]):
        if info["features"] != first["features"] or info["fps"] != first["fps"]:
            diff = sorted(set(info["features"]) ^ set(first["features"])) or "dtype/shape/names or fps"
            raise LtdataError(f"{p}: features or fps differ from {sources[0]} ({diff}); cannot merge")
    spec = spec_from_info(first)
    keys = ["data", "meta/episodes"] + [f"videos/{k}" for k in spec.video_keys]
    pos = {k: _Position() for k in keys}
    tasks: dict[str, int] = {}
    n_eps = n_frames = 0
    sides: list[pa.Table] = []
    all_rows: list[dict[str, Any]] = []
    for src in sources:
        eps = read_episodes(src).to_pylist()
        src_tasks = read_tasks(src)
        remap_task = {i: tasks.setdefault(t, len(tasks)) for i, t in sorted(src_tasks.items())}
        moved: dict[str, dict[tuple[int, int], tuple[int, int]]] = {k: {} for k in keys}
        for key in keys:
            for c, f in sorted({(r[f"{key}/chunk_index"], r[f"{key}/file_index"]) for r in eps}):
                pos[key].advance(spec.chunks_size)
                moved[key][(c, f)] = (pos[key].chunk, pos[key].file)
        for (c, f), (nc, nf) in moved["data"].items():
            table = pq.read_table(src / DATA_PATH.format(chunk_index=c, file_index=f))
            table = _shift_data(table, n_eps, n_frames, remap_task)
            path = out_root / DATA_PATH.format(chunk_index=nc, file_index=nf)
            path.parent.mkdir(parents=True, exist_ok=True)
            _write_row_group_per_episode(table, path)
        for vkey in spec.video_keys:
            for (c, f), (nc, nf) in moved[f"videos/{vkey}"].items():
                dst = out_root / VIDEO_PATH.format(video_key=vkey, chunk_index=nc, file_index=nf)
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src / VIDEO_PATH.format(video_key=vkey, chunk_index=c, file_index=f), dst)
        for r in eps:
            r = dict(r)
            for key in keys:
                r[f"{key}/chunk_index"], r[f"{key}/file_index"] = moved[key][(r[f"{key}/chunk_index"], r[f"{key}/file_index"])]
            r["episode_index"] += n_eps
            r["dataset_from_index"] += n_frames
            r["dataset_to_index"] += n_frames
            all_rows.append(r)
        side = read_sidecar(src)
        if side is not None:
            sides.append(side.set_column(side.schema.get_field_index("episode_index"), "episode_index",
                                         pa.array(np.asarray(side.column("episode_index").to_numpy()) + n_eps)))
        n_eps += len(eps)
        n_frames += sum(r["length"] for r in eps)
    _write_merged_episodes(out_root, all_rows)
    write_tasks(out_root, tasks)
    write_info(out_root, spec, n_eps, n_frames, len(tasks), {"train": f"0:{n_eps}"})
    if len(sides) == len(sources):
        write_sidecar(out_root, [], {"merged_from": [str(p) for p in sources]}, pa.concat_tables(sides, promote_options="default"))
    write_stats(out_root, aggregate_stats(out_root, spec))
    return {"episodes": n_eps, "frames": n_frames, "tasks": len(tasks)}


def _shift_data(table: pa.Table, eps: int, frames: int, remap_task: dict[int, int]) -> pa.Table:
    def put(t: pa.Table, name: str, values: np.ndarray) -> pa.Table:
        return t.set_column(t.schema.get_field_index(name), t.schema.field(name), pa.array(values, pa.int64()))

    table = put(table, "episode_index", table.column("episode_index").to_numpy() + eps)
    table = put(table, "index", table.column("index").to_numpy() + frames)
    lut = np.zeros(max(remap_task) + 1 if remap_task else 1, np.int64)
    for old, new in remap_task.items():
        lut[old] = new
    return put(table, "task_index", lut[table.column("task_index").to_numpy()])


def _write_merged_episodes(root: Path, rows: list[dict[str, Any]]) -> None:
    """Episode rows grouped by their meta/episodes file; index stats recomputed after the shift."""
    data = read_data(root)
    ep_col = data.column("episode_index").to_numpy()
    order = np.argsort(ep_col, kind="stable")
    bounds = np.searchsorted(ep_col[order], [r["episode_index"] for r in rows] + [np.inf])
    for i, r in enumerate(rows):
        sel = order[bounds[i]:bounds[i + 1]]
        for name in ("episode_index", "index", "task_index"):
            if f"stats/{name}/mean" in r:
                for stat, value in vector_stats(data.column(name).to_numpy()[sel].reshape(-1, 1)).items():
                    r[f"stats/{name}/{stat}"] = np.asarray(value).tolist()
    groups: dict[tuple[int, int], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]), []).append(r)
    schema = pa.Table.from_pylist(rows[:1]).schema
    for (c, f), group in sorted(groups.items()):
        path = root / EPISODES_PATH.format(chunk_index=c, file_index=f)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(group, schema=schema), path)


def _write_row_group_per_episode(table: pa.Table, path: Path) -> None:
    ep = table.column("episode_index").to_numpy()
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1], True])
    with pq.ParquetWriter(path, table.schema) as writer:
        for a, b in zip(starts[:-1], starts[1:]):
            writer.write_table(table.slice(a, b - a), row_group_size=b - a)
