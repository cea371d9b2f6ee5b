"""Any frame of an episode's video, by frame number, as JPEG: fast enough to scrub a 10-minute episode.

A camera video usually has a keyframe every few seconds (libx264: 250 frames), so showing frame k
from cold means decoding up to 250 frames. What we measured (benchmarks/annotate.py, docs/annotate.md):
a random seek in such a 640x360 source through the HTTP endpoint is slow at p99, a seek in a
*keyframe-dense proxy* (H.264, a keyframe every ``PROXY_GOP`` frames, no B-frames, ``fastdecode``)
decodes at most ``PROXY_GOP`` frames. So an episode whose source has longer GOPs gets a proxy, made
once (on a background thread, one core) and cached in the store under ``annotations/proxy/``, keyed by
the episode fingerprint; until it is ready the source itself is served.

``FrameReader`` keeps one decoder open per video and a cache of recently decoded frames (the GOP
around the last seek) and of JPEGs: stepping forward continues decoding instead of seeking,
stepping back inside the cached GOP costs one JPEG encode. Frame numbers are presentation order,
i.e. the store's ``frame_index`` (labels use them).
"""

from __future__ import annotations

import io
import json
import os
import threading
from collections import OrderedDict
from fractions import Fraction
from pathlib import Path

import numpy as np

from .. import video
from ..errors import RejectError
from ..progress import Progress, report
from ..schema import Reason, Stage
from ..store import FrameSource, Store, atomic_write_json

STAGE = Stage.ANNOTATE
PROXY_GOP = 15  # frames between keyframes in a proxy (measured: p99 seek ~GOP decodes + one JPEG)
PROXY_ABOVE_GOP = 2 * PROXY_GOP  # a source with a longer GOP gets a proxy (seeks would decode more)
MAX_WIDTH = 960  # wider sources are served (and proxied) at this width
JPEG_QUALITY = 85
DECODED_CACHE = 64  # decoded frames kept (about 4 proxy GOPs)
JPEG_CACHE = 256


def _jpeg(frame, quality: int = JPEG_QUALITY) -> bytes:
    from PIL import Image

    kw = {}
    if frame.width > MAX_WIDTH:
        kw = {"width": MAX_WIDTH, "height": round(frame.height * MAX_WIDTH / frame.width / 2) * 2,
              "interpolation": "AREA"}
    buf = io.BytesIO()
    Image.fromarray(frame.to_ndarray(format="rgb24", **kw)).save(buf, "JPEG", quality=quality)
    return buf.getvalue()


def video_index(path: Path, stream: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
    """(sorted pts of every frame, sorted pts of the keyframes, seconds per pts unit) from the packets,
    without decoding."""
    try:
        with video.open_input(path) as c:
            s = c.streams.video[stream]
            time_base = float(s.time_base)
            pts, keys = [], []
            for p in c.demux(s):
                if p.pts is None or not p.size:
                    continue
                pts.append(p.pts)
                if p.is_keyframe:
                    keys.append(p.pts)
    except (video.FFmpegError, OSError, IndexError) as exc:
        raise RejectError(STAGE, str(path), "", Reason.CORRUPT_CONTAINER, f"cannot read the video: {exc}") from None
    return np.sort(np.asarray(pts, np.int64)), np.sort(np.asarray(keys, np.int64)), time_base


class FrameReader:
    """Frame k of one video file as JPEG (thread-safe; one decoder, one lock)."""

    def __init__(self, path: str | Path, pts: np.ndarray | None = None, stream: int = 0):
        """`pts`: the presentation timestamp of each frame number (default: every frame of the file)."""
        self.path, self.stream_index = Path(path), stream
        all_pts, keys, self.time_base = video_index(self.path, stream)
        self.pts = all_pts if pts is None else np.asarray(pts, np.int64)
        self._number = {int(p): i for i, p in enumerate(self.pts)}
        key_numbers = sorted(self._number[int(k)] for k in keys if int(k) in self._number)
        self.keyframes = np.asarray(key_numbers or [0], np.int64)
        self.gop = int(np.diff(np.append(self.keyframes, len(self.pts))).max())  # most frames one seek decodes
        self._lock = threading.Lock()
        self._container = None
        self._decoder = None
        self._last = -2  # frame number the decoder produced last (-2: none since the last seek)
        self._frames: OrderedDict[int, object] = OrderedDict()
        self._jpegs: OrderedDict[int, bytes] = OrderedDict()

    def __len__(self) -> int:
        return len(self.pts)

    def jpeg(self, k: int) -> bytes:
        with self._lock:
            hit = self._jpegs.get(k)
            if hit is not None:
                self._jpegs.move_to_end(k)
                return hit
            data = _jpeg(self._frame(k))
            self._jpegs[k] = data
            while len(self._jpegs) > JPEG_CACHE:
                self._jpegs.popitem(last=False)
            return data

    def rgb(self, k: int) -> np.ndarray:
        with self._lock:
            return self._frame(k).to_ndarray(format="rgb24")

    def _frame(self, k: int):
        if not 0 <= k < len(self.pts):
            raise RejectError(STAGE, str(self.path), f"frame {k}", Reason.STORE_MISMATCH,
                              f"frame {k} is outside the video (0..{len(self.pts) - 1})")
        if k in self._frames:
            self._frames.move_to_end(k)
            return self._frames[k]
        try:
            if self._container is None:
                self._container = video.open_input(self.path)
            stream = self._container.streams.video[self.stream_index]
            key = int(self.keyframes[max(np.searchsorted(self.keyframes, k, side="right") - 1, 0)])
            floor = -1
            if not (key - 1 <= self._last < k):  # continuing would decode more than a seek: seek
                self._container.seek(int(self.pts[key]), stream=stream, backward=True, any_frame=False)
                self._decoder, self._last, floor = self._container.decode(stream), -2, key
            for frame in self._decoder:
                n = self._number.get(frame.pts)
                if n is None or n < floor:
                    continue  # not a listed frame, or a leading frame of an open GOP (its references are gone)
                self._last = n
                self._frames[n] = frame
                while len(self._frames) > DECODED_CACHE:
                    self._frames.popitem(last=False)
                if n >= k:
                    break
        except video.FFmpegError as exc:
            self._decoder, self._last = None, -2
            raise RejectError(STAGE, str(self.path), f"frame {k}", Reason.DECODE_ERROR,
                              f"cannot decode: {exc}") from None
        if k not in self._frames:
            self._decoder, self._last = None, -2
            raise RejectError(STAGE, str(self.path), f"frame {k}", Reason.DECODE_ERROR,
                              f"frame {k} (pts {self.pts[k]}) did not come out of the decoder")
        return self._frames[k]

    def close(self) -> None:
        with self._lock:
            if self._container is not None:
                self._container.close()
            self._container = self._decoder = None
            self._frames.clear()


class RecordReader:
    """Frames stored as encoded images (RLDS imports): JPEG rows are served as they are."""

    def __init__(self, source: FrameSource, records: np.ndarray):
        import pyarrow.parquet as pq

        self.path = Path(source.path)
        if not self.path.exists():
            raise RejectError(STAGE, str(self.path), "", Reason.MISSING_FILE, "image-record file not found")
        self._column = pq.read_table(self.path, columns=[source.column]).column(source.column)
        self._records, self._jpeg_rows = records, source.encoding.lower() in ("jpeg", "jpg")
        self.gop = 1

    def __len__(self) -> int:
        return len(self._records)

    def jpeg(self, k: int) -> bytes:
        from PIL import Image

        if not 0 <= k < len(self._records) or self._records[k] is None:
            raise RejectError(STAGE, str(self.path), f"frame {k}", Reason.STORE_MISMATCH, f"no record for frame {k}")
        data = self._column[int(self._records[k])].as_py()
        if self._jpeg_rows:
            return data
        buf = io.BytesIO()
        try:
            Image.open(io.BytesIO(data)).convert("RGB").save(buf, "JPEG", quality=JPEG_QUALITY)
        except Exception as exc:  # PIL raises many types for bad bytes
            raise RejectError(STAGE, str(self.path), f"frame {k}", Reason.DECODE_ERROR,
                              f"cannot decode image: {exc}") from None
        return buf.getvalue()

    def close(self) -> None:
        pass


def build_proxy(source: FrameSource, pts: np.ndarray, out: Path, *, progress: Progress | None = None) -> None:
    """Re-encode every listed frame of `source` (frame number = position in `pts`) as a keyframe-dense
    H.264 file at `out` (written to a temp name, renamed when whole)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}-{threading.get_ident()}")  # sessions may build at once
    try:
        with video.open_input(source.path) as src, video.open_output(tmp, format="mp4") as dst:
            written = _transcode_proxy(source, pts, src, dst, progress)
        if written != len(pts):
            raise RejectError(STAGE, source.path, f"frame {written}", Reason.DECODE_ERROR,
                              f"video ends after {written} of {len(pts)} frames")
        tmp.replace(out)
    except video.FFmpegError as exc:
        raise RejectError(STAGE, source.path, "", Reason.DECODE_ERROR, f"cannot make the seek proxy: {exc}") from None
    finally:
        tmp.unlink(missing_ok=True)


def _transcode_proxy(source: FrameSource, pts: np.ndarray, src, dst, progress: Progress | None) -> int:
    """Decode `src` and encode its listed frames, in order, into `dst`; the number of frames written."""
    number = {int(p): i for i, p in enumerate(pts)}
    ist = src.streams.video[source.stream]
    width, height = ist.codec_context.width, ist.codec_context.height
    if width > MAX_WIDTH:
        width, height = MAX_WIDTH, round(height * MAX_WIDTH / width / 2) * 2
    ost = video.add_video_stream(dst, "libx264", 30, width, height, time_base=Fraction(1, 30), options={
        "preset": "ultrafast", "tune": "fastdecode", "crf": "20", "g": str(PROXY_GOP), "keyint_min": str(PROXY_GOP),
        "sc_threshold": "0", "bf": "0", "threads": "1"})
    written = 0
    for frame in src.decode(ist):
        n = number.get(frame.pts)
        if n is None:
            continue
        if n != written:
            raise RejectError(STAGE, source.path, f"frame {written}", Reason.DECODE_ERROR,
                              f"frame {written} (pts {pts[written]}) did not come out of the decoder")
        img = frame.reformat(width=width, height=height, format="yuv420p", interpolation="AREA")
        img.pts, img.time_base = written, Fraction(1, 30)
        video.encode(dst, ost, img)
        written += 1
        if written % 300 == 0:
            report(progress, "proxy", 300, done=written, total=len(pts))
    video.flush(dst, ost)
    return written


class ProxyCache:
    """The store's proxies: `path` when a valid one exists; `build` makes one (fingerprint recorded beside it)."""

    def __init__(self, store_root: str | Path):
        self.root = Store(store_root).proxy_dir

    def _paths(self, episode_id: str, camera: str) -> tuple[Path, Path]:
        base = self.root / f"{episode_id}.{camera}"
        return base.with_suffix(".mp4"), base.with_suffix(".json")

    def path(self, episode_id: str, camera: str, fp: str, n_frames: int) -> Path | None:
        video, side = self._paths(episode_id, camera)
        try:
            meta = json.loads(side.read_text())
        except (OSError, ValueError):
            return None
        ok = video.exists() and meta.get("fingerprint") == fp and meta.get("frames") == n_frames
        return video if ok else None

    def build(self, episode_id: str, camera: str, fp: str, source: FrameSource, pts: np.ndarray,
              progress: Progress | None = None) -> Path:
        video, side = self._paths(episode_id, camera)
        build_proxy(source, pts, video, progress=progress)
        atomic_write_json(side, {"fingerprint": fp, "frames": int(len(pts)), "gop": PROXY_GOP, "source": source.path})
        return video
