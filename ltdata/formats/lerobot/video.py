"""LeRobot v3.0 videos: episodes encoded in pieces, remuxed into the rollover files, read back by time.

Episodes are encoded in pieces (``VideoPiece``, in worker processes): one mp4 holds one or
more episodes back to back, each starting on a forced keyframe, so one encoder serves many
episodes. The parent remuxes each episode's packets into the rollover files without
re-encoding (``RollingVideo``), so frame k of an episode sits exactly at
``from_timestamp + k / fps``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from ...errors import LtdataError
from ..plan import VideoCodec
from .layout import TIMESTAMP_TOLERANCE_S, VIDEO_PATH, FilePosition


def open_encoder(path: Path, fps: int, width: int, height: int, codec: VideoCodec):
    """An mp4 container + stream set up for constant-rate frames (pts = frame number)."""
    import av

    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole config at info level
    container = av.open(str(path), "w")
    stream = container.add_stream(codec.encoder, rate=fps, options={**codec.options(), **_encoder_threads(codec)})
    stream.width, stream.height, stream.pix_fmt = width, height, codec.pix_fmt
    stream.codec_context.time_base = Fraction(1, fps)
    return container, stream


def _encoder_threads(codec: VideoCodec) -> dict[str, str]:
    """Inside an executor's task, SVT-AV1 uses the cores the task may use (`executor.task_cpus`), not every
    core of the node. Its bitstream does not depend on its level of parallelism (checked: lp=1, 2 and
    auto give the same bytes), so this changes speed, never output. x264/x265 are left alone: their
    output does depend on the thread count."""
    from ...executor.base import task_cpus

    cpus = task_cpus()
    if codec.codec != "libsvtav1" or cpus is None:
        return {}
    return {"svtav1-params": f"lp={max(1, int(cpus))}"}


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


class RollingVideo:
    """Episode pieces remuxed back to back into videos/<key>/... files (no re-encoding)."""

    def __init__(self, root: Path, key: str, fps: int, limit_mb: float, chunks_size: int, start: FilePosition):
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
                self.close()
                self.pos.advance(self.chunks_size)
                path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.pos.chunk,
                                                     file_index=self.pos.file)
                path.parent.mkdir(parents=True, exist_ok=True)
                self._out = av.open(str(path), "w", options={"movflags": "faststart"})
                self._stream = self._out.add_stream_from_template(sstream, opaque=True)
                self._stream.time_base = sstream.time_base
                self._bytes = self._frames = 0
            if tb != self._stream.time_base:
                raise LtdataError(f"{piece}: time base {tb} differs from the open video file's "
                                  f"{self._stream.time_base}")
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

    def close(self) -> None:
        """Close the open file (if any); the next write opens a new one."""
        if self._out is not None:
            self._out.close()
            self._out = None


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
    from ...video import decode_threads, open_input  # the decode guard against FFmpeg's log callback (see there)

    with open_input(path) as c:
        s = decode_threads(c.streams.video[0])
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
