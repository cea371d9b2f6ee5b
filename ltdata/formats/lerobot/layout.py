"""LeRobot dataset v3.0: where each file lives and what the features and data columns look like.

Written from the format as stock ``LeRobotDataset`` (lerobot 0.4.x) reads it::

    meta/info.json  meta/stats.json  meta/tasks.parquet
    meta/episodes/chunk-XXX/file-YYY.parquet     one row per episode (offsets, video spans, stats)
    data/chunk-XXX/file-YYY.parquet              one row group per episode
    videos/<key>/chunk-XXX/file-YYY.mp4          episodes back to back, constant frame rate
    meta/ltdata/...                              ltdata's sidecar (stock LeRobot never looks there)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import pyarrow as pa

from ...errors import InputError
from ..plan import VideoCodec

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
SIDECAR_DIR = "meta/ltdata"
TIMESTAMP_TOLERANCE_S = 1e-4  # what LeRobotDataset accepts between a query and a decoded frame
# Always-present features: name -> dtype.
DEFAULT_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                    "index": "int64", "task_index": "int64"}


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


@dataclass
class FilePosition:
    chunk: int = 0
    file: int = -1  # -1: no file opened yet

    def advance(self, chunks_size: int) -> None:
        self.file += 1
        if self.file >= chunks_size:
            self.chunk, self.file = self.chunk + 1, 0


def split_ranges_text(indices: list[int]) -> str:
    """[0,1,2,5,6] -> "0:3,5:7" (LeRobot's "start:stop" split notation, comma-joined when broken)."""
    out, start, prev = [], None, None
    for i in sorted(indices):
        if start is None:
            start = prev = i
        elif i == prev + 1:
            prev = i
        else:
            out.append(f"{start}:{prev + 1}")
            start = prev = i
    if start is not None:
        out.append(f"{start}:{prev + 1}")
    return ",".join(out)


def split_indices(text: str, where: str) -> list[int]:
    """Inverse of :func:`split_ranges_text`; `where` names the file and split in the error."""
    out: list[int] = []
    for part in str(text).split(","):
        try:
            start, stop = (int(v) for v in part.split(":"))
        except ValueError:
            raise InputError(f"{where} = {text!r}; expected 'START:STOP'") from None
        out.extend(range(start, stop))
    return out
