"""Video access with PyAV: probing without pixels (sample tables or demux) and low-resolution grey decoding."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from .. import video
from ..errors import RejectError
from ..schema import Reason
from .mp4_index import MP4_SUFFIXES, Mp4Track, cut_box, read_mp4_track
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


def _require_file(path: Path) -> None:
    if not path.exists():
        raise RejectError(STAGE, str(path), "", Reason.MISSING_FILE, "video file not found")


def _open(path: Path):
    _require_file(path)
    try:
        container = video.open_input(path)
    except (video.FFmpegError, OSError, UnicodeDecodeError) as exc:
        raise RejectError(STAGE, str(path), "", Reason.CORRUPT_CONTAINER, f"cannot open container: {exc}") from None
    if not container.streams.video:
        container.close()
        raise RejectError(STAGE, str(path), "", Reason.NO_FRAMES, "container has no video stream (or no frames)")
    return container


def _mp4_track(path: Path) -> Mp4Track | None:
    """An MP4/MOV's video track from its sample tables (None for other containers, or tables this
    reader cannot use). Either way a cut file is a reject naming it, whichever way the PTS are then
    read: sample data past the end of the file when the tables say where it lies, else (fragmented
    files) a top-level box that runs past the end."""
    if path.suffix.lower() not in MP4_SUFFIXES:
        return None
    try:
        track = read_mp4_track(path)
    except (struct.error, ValueError, OSError):
        track = None  # malformed tables: the demux reports what is wrong
    if track is not None:
        past = track.first_sample_past_eof()
        if past is not None:
            raise RejectError(STAGE, str(path), f"packet {past}", Reason.CORRUPT_CONTAINER,
                              f"truncated container: sample {past} of {track.n_samples} lies past the end of the file")
        return track
    cut = cut_box(path)
    if cut is not None:
        kind, at, end, size = cut
        raise RejectError(STAGE, str(path), f"byte {at}", Reason.CORRUPT_CONTAINER,
                          f"truncated container: its {kind!r} box at byte {at} runs to byte {end}, "
                          f"the file ends at {size}")
    return None


def _table_pts(stream, track: Mp4Track | None) -> np.ndarray | None:
    """The tables' PTS when they describe the track exactly as FFmpeg reports it, else None."""
    if track is None or track.pts is None:
        return None
    if stream.time_base != Fraction(1, track.timescale) or stream.frames != track.n_samples:
        return None
    return track.pts


@dataclass(frozen=True)
class _Packets:
    pts: np.ndarray  # int64, demux order
    end: int  # largest pts + duration


def _demux(path: Path, container, stream) -> _Packets:
    pts: list[int] = []
    end = 0
    try:
        for packet in container.demux(stream):
            if packet.pts is None:  # the flush packet
                continue
            pts.append(packet.pts)
            end = max(end, packet.pts + (packet.duration or 0))
    except video.FFmpegError as exc:
        raise RejectError(STAGE, str(path), f"packet {len(pts)}", Reason.CORRUPT_CONTAINER,
                          f"truncated or corrupt container: {exc}") from None
    return _Packets(np.asarray(pts, np.int64), end)


def _check_complete(path: Path, container, stream, packets: _Packets, declared_count: int) -> None:
    """A demux that ends early ends quietly: compare what was read with what the container declares
    (sample count, else duration). Muxers differ on whether a duration counts from the first PTS, so
    only packets ending before both readings (by 1.5 frames) are a cut."""
    n = packets.pts.size
    if declared_count and n < declared_count:
        raise RejectError(STAGE, str(path), f"packet {n}", Reason.CORRUPT_CONTAINER,
                          f"truncated container: it declares {declared_count} frames, only {n} can be read")
    if n < 2:
        return
    tb = float(stream.time_base)
    if stream.duration:
        duration, start = stream.duration * tb, (stream.start_time or 0) * tb
    elif container.duration:
        duration, start = container.duration / 1e6, (container.start_time or 0) / 1e6
    else:
        return  # nothing declared (e.g. live Matroska): what was read is all that can be known
    frame_s = float(np.median(np.diff(np.sort(packets.pts)))) * tb
    end = packets.end * tb
    if end < min(duration, start + duration) - 1.5 * frame_s:
        raise RejectError(STAGE, str(path), f"packet {n}", Reason.CORRUPT_CONTAINER,
                          f"truncated container: it declares {duration:.3f} s, its packets end at {end:.3f} s")


def probe_video(path: Path) -> VideoInfo:
    """Frame PTS without decoding: from an MP4/MOV's sample tables, else from the demuxed packets
    checked against what the container declares; container faults become rejects.

    A one-track MP4 whose tables give the PTS and whose codec they name is not even opened with
    FFmpeg: opening probes the stream (for H.264 with B-frames ~7 ms, most of a minute's demux)."""
    _require_file(path)
    track = _mp4_track(path)
    if track is not None and track.pts is not None and track.codec is not None:
        return _video_info(path, track.pts, (1, track.timescale), track.width, track.height, track.codec, 0)
    container = _open(path)
    try:
        stream = container.streams.video[0]
        arr = _table_pts(stream, track)
        if arr is None:
            packets = _demux(path, container, stream)
            # an MP4's tables were checked above (exactly); other containers by their declared count
            _check_complete(path, container, stream, packets, 0 if track else int(stream.frames or 0))
            arr = packets.pts
        tb = stream.time_base
        ctx = stream.codec_context
        return _video_info(path, arr, (tb.numerator, tb.denominator), ctx.width, ctx.height, ctx.name, stream.index)
    finally:
        container.close()


def _video_info(path: Path, pts, time_base: tuple[int, int], width: int, height: int, codec: str,
                index: int) -> VideoInfo:
    arr = np.sort(np.asarray(pts, dtype=np.int64))
    if not arr.size:
        raise RejectError(STAGE, str(path), "", Reason.NO_FRAMES, "video has zero frames")
    if np.any(np.diff(arr) == 0):
        i = int(np.flatnonzero(np.diff(arr) == 0)[0]) + 1
        raise RejectError(STAGE, str(path), f"frame {i}", Reason.DUPLICATE_TIME, "two frames share one PTS")
    return VideoInfo(path, arr, time_base, width, height, codec, index)


def iter_grey(path: Path, width: int) -> Iterator[tuple[int, np.ndarray]]:
    """(pts, grey image about `width` wide) for every frame, reading the luma plane directly."""
    container = _open(path)
    try:
        stream = video.decode_threads(container.streams.video[0])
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
        except video.FFmpegError as exc:
            raise RejectError(STAGE, str(path), "decode", Reason.DECODE_ERROR, f"cannot decode: {exc}") from None
    finally:
        container.close()
