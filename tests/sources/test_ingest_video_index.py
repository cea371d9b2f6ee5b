"""Frame PTS from MP4 sample tables (plain ingest's fast path) agree with PyAV's demux, files the
tables cannot describe exactly fall back to the demux, and truncated media data is a reject."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest

from ltdata.errors import RejectError
from ltdata.sources import video as video_mod
from ltdata.sources.mp4_index import read_mp4_track
from ltdata.sources.video import probe_video


def _write(path: Path, codec: str = "libx264", frames: int = 40, options: dict | None = None,
           container_options: dict | None = None, rate: int = 30) -> Path:
    rng = np.random.default_rng(0)
    with av.open(str(path), "w", options=container_options or {}) as out:
        stream = out.add_stream(codec, rate=rate, options=options or {})
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for i in range(frames):
            frame = av.VideoFrame.from_ndarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), format="rgb24")
            frame.pts = i
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return path


def _demuxed_pts(path: Path) -> np.ndarray:
    with av.open(str(path)) as c:
        return np.sort([p.pts for p in c.demux(c.streams.video[0]) if p.pts is not None])


@pytest.mark.parametrize("name,options,container_options,frames", [
    ("plain.mp4", {"bf": "0"}, {}, 40),
    ("faststart.mp4", {"bf": "0"}, {"movflags": "faststart"}, 40),
    ("plain.mov", {"bf": "0"}, {}, 40),
    # libx264's default B-frames: composition offsets and one edit starting at the first frame's offset
    ("bframes.mp4", {}, {}, 41),
    ("bframes_faststart.mp4", {}, {"movflags": "faststart"}, 77),
    ("bframes5_gop7.mp4", {"bf": "5", "g": "7"}, {}, 33),
    ("bframes.mov", {"bf": "2"}, {}, 40),
])
def test_sample_tables_give_the_demuxed_pts(tmp_path, name, options, container_options, frames):
    path = _write(tmp_path / name, frames=frames, options=options, container_options=container_options)
    track = read_mp4_track(path)
    assert track is not None and track.pts is not None and track.first_sample_past_eof() is None
    np.testing.assert_array_equal(np.sort(track.pts), _demuxed_pts(path))
    info = probe_video(path)
    np.testing.assert_array_equal(info.pts, _demuxed_pts(path))
    with av.open(str(path)) as c:  # what the tables say is what FFmpeg says
        s = c.streams.video[0]
        assert (info.codec, info.width, info.height, info.stream_index) == (s.codec_context.name, s.codec_context.width,
                                                                          s.codec_context.height, s.index)
        assert info.time_base == (s.time_base.numerator, s.time_base.denominator)


def _offset_start(path: Path) -> Path:
    """First PTS at 10 frames: the muxer writes an empty edit first (FFmpeg shifts the track by it)."""
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=30, options={"bf": "0"})
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for i in range(30):
            frame = av.VideoFrame.from_ndarray(np.full((48, 64, 3), 8 * i, np.uint8), format="rgb24")
            frame.pts = i + 10
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return path


def test_files_the_tables_cannot_describe_are_demuxed(tmp_path):
    fragmented = _write(tmp_path / "fragmented.mp4", options={"bf": "0"},
                        container_options={"movflags": "frag_keyframe+empty_moov"})
    assert read_mp4_track(fragmented) is None
    np.testing.assert_array_equal(probe_video(fragmented).pts, _demuxed_pts(fragmented))
    offset = _offset_start(tmp_path / "offset.mp4")
    track = read_mp4_track(offset)
    assert track is not None and track.pts is None  # sample extents known, PTS left to FFmpeg's edit rules
    np.testing.assert_array_equal(probe_video(offset).pts, _demuxed_pts(offset))


@pytest.mark.parametrize("options", [{"bf": "0"}, {}])
def test_the_fast_path_is_taken_with_and_without_bframes(tmp_path, monkeypatch, options):
    """Plain ingest reads a one-track MP4's tables only: no demux, and no FFmpeg open (which probes)."""
    path = _write(tmp_path / "v.mp4", options=options)
    monkeypatch.setattr(video_mod, "_open", lambda *a: pytest.fail("opened although the tables describe the track"))
    assert video_mod.probe_video(path).n_frames == 40


@pytest.mark.parametrize("options", [{"bf": "0"}, {}], ids=["no-bframes", "bframes"])
def test_truncated_media_data_is_a_reject(tmp_path, options):
    path = _write(tmp_path / "cut.mp4", frames=60, options=options, container_options={"movflags": "faststart"})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - len(data) // 4])  # moov (at the front) intact, mdat cut short
    with pytest.raises(RejectError) as err:
        probe_video(path)
    assert err.value.reject.reason == "corrupt_container" and "past the end of the file" in err.value.reject.message
    assert err.value.reject.record.startswith("packet ") and err.value.reject.file == str(path)


def test_cut_mp4_is_a_reject_when_the_pts_need_a_demux(tmp_path):
    """Tables that cannot give the PTS (an edit FFmpeg applies) still say where every sample's data
    lies: a demux that stops quietly at the cut is no longer believed."""
    path = _offset_start(tmp_path / "offset.mp4")
    fast = tmp_path / "offset_faststart.mp4"
    with av.open(str(path)) as src, av.open(str(fast), "w", options={"movflags": "faststart"}) as dst:
        stream = dst.add_stream_from_template(src.streams.video[0])
        for packet in src.demux(src.streams.video[0]):
            if packet.dts is not None:
                packet.stream = stream
                dst.mux(packet)
    assert read_mp4_track(fast).pts is None
    data = fast.read_bytes()
    fast.write_bytes(data[: int(len(data) * 0.7)])
    with pytest.raises(RejectError) as err:
        probe_video(fast)
    assert err.value.reject.reason == "corrupt_container" and err.value.reject.file == str(fast)


@pytest.mark.parametrize("name,codec,options", [
    ("cut.mkv", "libx264", {}), ("cut.webm", "libvpx", {}), ("cut.avi", "libx264", {}), ("cut.flv", "libx264", {}),
    ("fragmented.mp4", "libx264", {"movflags": "frag_keyframe+empty_moov"}),  # the last fragment runs past the end
])
def test_cut_files_of_other_containers_are_rejects(tmp_path, name, codec, options):
    """No sample tables: the packets read are compared with the declared frame count or duration, and
    ISO-BMFF boxes with the file size."""
    path = _write(tmp_path / name, codec=codec, frames=60, options={"g": "10"}, container_options=options)
    assert probe_video(path).n_frames == 60
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(RejectError) as err:
        probe_video(path)
    assert err.value.reject.reason == "corrupt_container" and "truncated" in err.value.reject.message
