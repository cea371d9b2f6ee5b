"""Frame-accurate random access for the annotation player: every frame number shows exactly that frame."""

from __future__ import annotations

import io
import random
from fractions import Fraction

import numpy as np
import pytest
from PIL import Image

from ltdata.annotate.video import PROXY_GOP, FrameReader, ProxyCache, build_proxy, video_index
from ltdata.errors import RejectError
from ltdata.store import FrameSource

BITS, W, H = 9, 288, 96


def _numbered_video(path, n: int, **options) -> None:
    """Frame k shows k in binary (white/black bands), encoded by libx264 with B-frames (reordered PTS)."""
    import av

    with av.open(str(path), "w") as out:
        s = out.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.options = {"preset": "veryfast", "g": "50", "keyint_min": "50", "sc_threshold": "0", **options}
        for k in range(n):
            img = np.zeros((H, W, 3), np.uint8)
            for b in range(BITS):
                if k >> b & 1:
                    img[:, b * (W // BITS):(b + 1) * (W // BITS)] = 255
            frame = av.VideoFrame.from_ndarray(img, format="rgb24")
            frame.pts, frame.time_base = k, Fraction(1, 30)
            for p in s.encode(frame):
                out.mux(p)
        for p in s.encode():
            out.mux(p)


def _shown(jpeg: bytes) -> int:
    img = np.asarray(Image.open(io.BytesIO(jpeg)).convert("L"))
    centres = img[img.shape[0] // 2, [int((b + 0.5) * img.shape[1] / BITS) for b in range(BITS)]]
    return int(sum(1 << b for b, v in enumerate(centres) if v > 128))


@pytest.fixture(scope="module")
def numbered(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "numbered.mp4"
    _numbered_video(path, 240, bf="3")
    import av

    with av.open(str(path)) as c:
        decode_order = [p.pts for p in c.demux(video=0) if p.pts is not None]
    assert decode_order != sorted(decode_order)  # B-frames: the decoder's order is not the frames' order
    return path


def test_any_frame_in_any_order_is_that_frame(numbered):
    reader = FrameReader(numbered)
    assert len(reader) == 240 and reader.gop == 50
    order = [0, 239, 57, 58, 59, 50, 49, 48, 10, 9, 150, 150, 101, 100, 99, 1]
    order += random.Random(0).sample(range(240), 60)
    assert [_shown(reader.jpeg(k)) for k in order] == order
    assert [_shown(reader.jpeg(k)) for k in range(120, 180)] == list(range(120, 180))  # playback: decode continues
    with pytest.raises(RejectError, match="outside the video"):
        reader.jpeg(240)
    reader.close()


def test_the_proxy_has_every_frame_and_short_gops(numbered, tmp_path):
    pts = video_index(numbered)[0]
    cache = ProxyCache(tmp_path)
    assert cache.path("ep", "main", "fp1", len(pts)) is None
    path = cache.build("ep", "main", "fp1", FrameSource("video", str(numbered)), pts)
    assert cache.path("ep", "main", "fp1", len(pts)) == path
    assert cache.path("ep", "main", "other-fingerprint", len(pts)) is None  # re-ingested: a new proxy is due
    proxy = FrameReader(path)
    assert len(proxy) == 240 and proxy.gop == PROXY_GOP
    order = random.Random(1).sample(range(240), 80)
    assert [_shown(proxy.jpeg(k)) for k in order] == order


def test_a_listed_frame_the_decoder_never_gives_is_an_error(numbered, tmp_path):
    pts = video_index(numbered)[0]
    listed = np.concatenate([pts[:100], [pts[99] + 1], pts[100:]])  # a frame table row that is not in the video
    with pytest.raises(RejectError, match="did not come out of the decoder"):
        FrameReader(numbered, listed).jpeg(100)
    with pytest.raises(RejectError, match="did not come out"):
        build_proxy(FrameSource("video", str(numbered)), listed, tmp_path / "p.mp4")
    assert not (tmp_path / "p.mp4").exists()
