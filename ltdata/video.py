"""PyAV in one place: open a video to read or write, add an encoder stream, encode RGB frames.

Every module that touches video files goes through these functions, so container options, the
frame format (``rgb24`` in, the encoder's pixel format out) and the error type are chosen once.
PyAV is imported on first use: importing a stage stays cheap (``import av`` costs ~0.4 s cold).
Decoding loops stay with their callers (they differ in what they keep); errors arrive as
``video.FFmpegError``, which callers turn into rejects naming the file and frame.
"""

from __future__ import annotations

import importlib
import itertools
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

# and FFmpegError (module __getattr__)
__all__ = ["add_video_stream", "decode_threads", "encode", "flush", "open_input", "open_output", "pyav", "rgb_frame",
           "write_rgb_video"]


def pyav() -> ModuleType:
    """The `av` module (a core dependency), imported on first use."""
    return importlib.import_module("av")


def __getattr__(name: str) -> Any:
    """``video.FFmpegError``: PyAV's error base class, without importing PyAV with this module."""
    if name == "FFmpegError":
        return pyav().error.FFmpegError
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def open_input(path: str | Path) -> Any:
    """A container to demux and decode (close it, or use it as a context manager).

    FFmpeg's logs go nowhere while decoding: a Python log callback (the one `av.logging.set_level` installs,
    as importing torchvision < 0.26 does, LeRobot 0.4.4's range) is called from FFmpeg's frame threads, which
    then wait for the GIL that the decoding thread holds: a deadlock (seen in
    tests/stages/publish/test_publish_lerobot_interop.py)."""
    av = pyav()
    av.logging.set_level(None)
    return av.open(str(path))


def decode_threads(stream: Any) -> Any:
    """Let FFmpeg decode `stream` with frame threads, as many as the running task may use (its executor's
    share or reservation, `executor.task_cpus`), or FFmpeg's own choice outside a worker. Decoded pixels do
    not depend on the thread count; a 1-CPU task that decodes on every core would only steal its neighbours'."""
    from .executor.base import task_cpus

    cpus = task_cpus()
    stream.thread_type = "AUTO"
    if cpus is not None:
        stream.thread_count = max(1, int(cpus))
    return stream


def open_output(path: str | Path, *, format: str | None = None, options: dict[str, str] | None = None) -> Any:
    """A container to mux into; `format` defaults to the file suffix, `options` are muxer options."""
    return pyav().open(str(path), "w", format=format, options=options)


def add_video_stream(container: Any, codec: str, rate: Fraction | int, width: int, height: int, *,
                     pix_fmt: str = "yuv420p", time_base: Fraction | None = None,
                     options: dict[str, str] | None = None, bit_rate: int | None = None) -> Any:
    """An encoder stream of `width` x `height` frames at `rate` frames per second."""
    stream = container.add_stream(codec, rate=rate)
    stream.width, stream.height, stream.pix_fmt = width, height, pix_fmt
    if time_base is not None:
        stream.time_base = time_base
    if bit_rate:
        stream.bit_rate = bit_rate
    if options is not None:
        stream.options = options
    return stream


def rgb_frame(rgb: np.ndarray) -> Any:
    """An HxWx3 uint8 array as a PyAV frame (the encoder converts it to its pixel format)."""
    return pyav().VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")


def encode(container: Any, stream: Any, frame: Any) -> None:
    """Encode one frame and mux the packets it completes."""
    for packet in stream.encode(frame):
        container.mux(packet)


def flush(container: Any, stream: Any) -> None:
    """Drain the encoder (the frames it still holds) into the container."""
    for packet in stream.encode():
        container.mux(packet)


def write_rgb_video(path: str | Path, frames: Iterable[np.ndarray], fps: int, codec: str = "libx264",
                    pix_fmt: str = "yuv420p") -> None:
    """Encode RGB frames (all one size, at least one) to a video file at `path` (not atomic: the
    caller writes to a temporary name and renames)."""
    frames = iter(frames)
    first = next(frames)
    with open_output(path) as container:
        stream = add_video_stream(container, codec, fps, first.shape[1], first.shape[0], pix_fmt=pix_fmt)
        for rgb in itertools.chain([first], frames):
            encode(container, stream, rgb_frame(rgb))
        flush(container, stream)
