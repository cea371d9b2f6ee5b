"""Video access with PyAV: probing without pixels (sample tables or demux) and low-resolution grey decoding."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import numpy as np

from ..errors import RejectError
from ..schema import Reason
from .mp4_index import MP4_SUFFIXES, read_mp4_track
from .tables import STAGE


@dataclass(frozen=True)
class VideoInfo:
    path: Path
    pts: np.ndarray  # int64 presentation times, sorted (one per frame)
    time_base: tuple[int, int]
    width: int
    height: int
    codec: str
    stream_index: int

    @property
    def n_frames(self) -> int:
        return int(self.pts.size)

    def video_time_s(self) -> np.ndarray:
        """Seconds from the first frame's PTS: the timeline labels refer to."""
        num, den = self.time_base
        return (self.pts - self.pts[0]).astype(np.float64) * num / den

    def pts_ns(self) -> np.ndarray:
        num, den = self.time_base
        return (self.pts.astype(np.float64) * num / den * 1e9).round().astype(np.int64)


def _open(path: Path):
    import av

    if not path.exists():
        raise RejectError(STAGE, str(path), "", Reason.MISSING_FILE, "video file not found")
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, UnicodeDecodeError) as exc:
        raise RejectError(STAGE, str(path), "", Reason.CORRUPT_CONTAINER, f"cannot open container: {exc}") from None
    if not container.streams.video:
        container.close()
        raise RejectError(STAGE, str(path), "", Reason.NO_FRAMES, "container has no video stream (or no frames)")
    return container


def _index_pts(path: Path, stream) -> np.ndarray | None:
    """PTS from an MP4/MOV's sample tables when they agree with what FFmpeg sees, else None."""
    if path.suffix.lower() not in MP4_SUFFIXES:
        return None
    try:
        track = read_mp4_track(path)
    except (struct.error, ValueError, OSError):
        return None  # malformed tables: the demux reports what is wrong
    if track is None or stream.time_base != Fraction(1, track.timescale) or stream.frames != track.pts.size:
        return None
    past = track.first_sample_past_eof()
    if past is not None:
        raise RejectError(STAGE, str(path), f"packet {past}", Reason.CORRUPT_CONTAINER,
                          f"truncated container: sample {past}'s data lies past the end of the file")
    return track.pts


def probe_video(path: Path) -> VideoInfo:
    """Frame PTS without decoding: from an MP4/MOV's sample tables, else from the demuxed packets;
    container faults become rejects."""
    import av

    container = _open(path)
    try:
        stream = container.streams.video[0]
        arr = _index_pts(path, stream)
        if arr is None:
            pts: list[int | None] = []
            try:
                pts.extend(packet.pts for packet in container.demux(stream))
            except av.error.FFmpegError as exc:
                raise RejectError(STAGE, str(path), f"packet {len(pts)}", Reason.CORRUPT_CONTAINER,
                                  f"truncated or corrupt container: {exc}") from None
            arr = [p for p in pts if p is not None]  # the flush packet has no PTS
        arr = np.sort(np.asarray(arr, dtype=np.int64))
        if not arr.size:
            raise RejectError(STAGE, str(path), "", Reason.NO_FRAMES, "video has zero frames")
        if np.any(np.diff(arr) == 0):
            i = int(np.flatnonzero(np.diff(arr) == 0)[0]) + 1
            raise RejectError(STAGE, str(path), f"frame {i}", Reason.DUPLICATE_TIME, "two frames share one PTS")
        tb = stream.time_base
        ctx = stream.codec_context
        return VideoInfo(path, arr, (tb.numerator, tb.denominator), ctx.width, ctx.height, ctx.name, stream.index)
    finally:
        container.close()


def iter_grey(path: Path, width: int) -> Iterator[tuple[int, np.ndarray]]:
    """(pts, grey image about `width` wide) for every frame, reading the luma plane directly."""
    import av

    container = _open(path)
    try:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        step = None
        try:
            for frame in container.decode(stream):
                if frame.format.name in ("yuv420p", "yuvj420p", "yuv422p", "yuv444p", "nv12", "gray"):
                    plane = frame.planes[0]
                    luma = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)[:, : plane.width]
                else:
                    luma = frame.to_ndarray(format="gray")
                if step is None:
                    step = max(1, luma.shape[1] // width)
                yield frame.pts, luma[::step, ::step]
        except av.error.FFmpegError as exc:
            raise RejectError(STAGE, str(path), "decode", Reason.DECODE_ERROR, f"cannot decode: {exc}") from None
    finally:
        container.close()
