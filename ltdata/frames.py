"""Frames out of the store's frame sources, resized for policies, as numpy RGB.

One entry point, :func:`iter_frames`, serves the publishers (LeRobot, RLDS) and the trainer:
give it a source, its frame table and the frame indices you want; it yields
``(frame_index, rgb)`` once per distinct index, in increasing order.

Video sources are decoded once, front to back. Where the next wanted frame lies more than
``seek_gap`` frames ahead, the decoder seeks (to the keyframe at or before it) instead of
decoding the span in between. Resizing goes through swscale (PyAV ``reformat``) with a proper
filter (area by default: the right one for downscaling), fused with the RGB conversion.
Image-record sources (imports) decode their JPEG/PNG rows the same way.
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from . import video
from .errors import RejectError
from .schema import Reason, Stage
from .store import FrameSource

STAGE = Stage.FRAMES
SEEK_GAP = 48  # frames; a seek + keyframe decode costs about this many sequential decodes


@dataclass(frozen=True)
class Resize:
    """Target size and swscale filter (AREA, BICUBIC, BILINEAR, LANCZOS...). 0 x 0 keeps the source size."""

    width: int = 0
    height: int = 0
    interpolation: str = "AREA"


def iter_frames(
    source: FrameSource,
    frame_table: pa.Table,
    indices: Iterable[int],
    resize: Resize = Resize(),
    *,
    seek_gap: int = SEEK_GAP,
) -> Iterator[tuple[int, np.ndarray]]:
    """Yield (frame_index, HxWx3 uint8 RGB) for each distinct wanted index, ascending.

    Raises RejectError (file, frame, reason) when the source is missing, cannot be decoded, or
    ends before a wanted frame.
    """
    wanted = np.unique(np.asarray(list(indices), dtype=np.int64))
    if wanted.size == 0:
        return
    n = frame_table.num_rows
    if wanted[0] < 0 or wanted[-1] >= n:
        bad = int(wanted[0] if wanted[0] < 0 else wanted[-1])
        raise RejectError(STAGE, source.path, f"frame {bad}", Reason.STORE_MISMATCH,
                          f"frame index outside the frame table (0..{n - 1})")
    if source.kind == "video":
        pts = frame_table.column("pts").to_numpy()
        yield from _iter_video(source, pts, wanted, resize, seek_gap)
    elif source.kind == "image_records":
        records = frame_table.column("record").to_numpy(zero_copy_only=False)
        yield from _iter_records(source, records, wanted, resize)
    else:
        raise RejectError(STAGE, source.path, "", Reason.BAD_FEATURE, f"unknown frame source kind {source.kind!r}")


def _to_rgb(frame, resize: Resize) -> np.ndarray:
    kw = {}
    if resize.width and resize.height and (frame.width, frame.height) != (resize.width, resize.height):
        kw = {"width": resize.width, "height": resize.height, "interpolation": resize.interpolation}
    return frame.reformat(format="rgb24", **kw).to_ndarray()


def _iter_video(source: FrameSource, pts: np.ndarray, wanted: np.ndarray, resize: Resize,
                seek_gap: int) -> Iterator[tuple[int, np.ndarray]]:
    path = Path(source.path)
    if not path.exists():
        raise RejectError(STAGE, str(path), "", Reason.MISSING_FILE, "source video not found")
    try:
        container = video.open_input(path)
    except (video.FFmpegError, OSError) as exc:
        raise RejectError(STAGE, str(path), "", Reason.CORRUPT_CONTAINER, f"cannot open: {exc}") from None
    by_pts = {int(p): i for i, p in enumerate(pts)}
    try:
        stream = video.decode_threads(container.streams.video[source.stream])
        k, last = 0, -1  # next position in `wanted`; frame index of the last decoded frame
        while k < wanted.size:
            if wanted[k] - last > seek_gap:
                container.seek(int(pts[wanted[k]]), stream=stream, backward=True, any_frame=False)
            try:
                for frame in container.decode(stream):
                    fi = by_pts.get(frame.pts)
                    if fi is None or fi <= last:
                        continue  # unlisted, or already passed (a seek may land before `last`)
                    last = fi
                    if wanted[k] < fi:  # the wanted frame never came out of the decoder
                        raise RejectError(STAGE, str(path), f"frame {wanted[k]}", Reason.DECODE_ERROR,
                                          f"frame {wanted[k]} (pts {pts[wanted[k]]}) could not be decoded")
                    if wanted[k] == fi:
                        yield fi, _to_rgb(frame, resize)
                        k += 1
                        if k == wanted.size:
                            return
                    if wanted[k] - last > seek_gap:
                        break
                else:
                    raise RejectError(STAGE, str(path), f"frame {wanted[k]}", Reason.DECODE_ERROR,
                                      f"video ends before frame {wanted[k]} of {pts.size}")
            except video.FFmpegError as exc:
                raise RejectError(STAGE, str(path), f"frame {wanted[k]}", Reason.DECODE_ERROR,
                                  f"cannot decode: {exc}") from None
    finally:
        container.close()


def _iter_records(source: FrameSource, records: np.ndarray, wanted: np.ndarray,
                  resize: Resize) -> Iterator[tuple[int, np.ndarray]]:
    import pyarrow.parquet as pq
    from PIL import Image

    path = Path(source.path)
    if not path.exists():
        raise RejectError(STAGE, str(path), "", Reason.MISSING_FILE, "image-record file not found")
    column = pq.read_table(path, columns=[source.column]).column(source.column)
    for fi in wanted:
        rec = records[fi]
        if rec is None or not 0 <= int(rec) < len(column):
            raise RejectError(STAGE, str(path), f"frame {fi}", Reason.STORE_MISMATCH, f"record {rec} not in the file")
        data = column[int(rec)].as_py()
        try:
            img = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
        except Exception as exc:  # PIL raises many types for bad bytes
            raise RejectError(STAGE, str(path), f"record {rec}", Reason.DECODE_ERROR,
                              f"cannot decode image: {exc}") from None
        yield int(fi), _to_rgb(video.rgb_frame(img), resize)


def read_frames(source: FrameSource, frame_table: pa.Table, indices: Iterable[int],
                resize: Resize = Resize()) -> np.ndarray:
    """(len(indices), H, W, 3) uint8 in the order asked (repeats allowed): for notebooks and tests."""
    idx = np.asarray(list(indices), dtype=np.int64)
    got = dict(iter_frames(source, frame_table, idx, resize))
    if idx.size == 0:
        return np.zeros((0, max(resize.height, 0), max(resize.width, 0), 3), np.uint8)
    return np.stack([got[int(i)] for i in idx])
