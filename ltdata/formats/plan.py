"""What the publish stage hands every format: the planned output episodes, the finished ones, and
the job (rate, cameras, image size, codec, file limits). Plain data: formats and the stage both
import it, and it imports neither."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import LtdataError

ENCODERS = {"libsvtav1": "libsvtav1", "h264": "libx264", "hevc": "libx265"}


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


@dataclass(frozen=True)
class PlannedEpisode:
    """One output episode: steps first..last (inclusive) of one run of one store episode."""

    key: str  # stable identity (segment id, or "<episode>:run<r>")
    source: str  # store episode id
    run: int
    first_step: int
    last_step: int
    task: str
    split: str
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return self.last_step - self.first_step + 1


@dataclass
class PublishedEpisode:
    """A finished output episode as the parent hands it to a format writer (store names)."""

    planned: PlannedEpisode
    length: int
    vectors: dict[str, np.ndarray]  # store column -> (length, d) float64
    image_hists: dict[str, np.ndarray]  # camera -> (3, 256) value counts
    artifacts: dict[str, Any]
    sidecar: dict[str, Any]


@dataclass(frozen=True)
class Job:
    """What every worker and writer needs to know about the dataset being published."""

    fps: int
    robot_type: str
    cameras: tuple[str, ...]
    extras: tuple[str, ...]  # extra robot columns (store names without "extra.")
    width: int
    height: int
    interpolation: str
    codec: VideoCodec
    chunks_size: int
    data_files_size_in_mb: float
    video_files_size_in_mb: float
