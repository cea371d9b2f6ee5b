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


@pytest.mark.parametrize("name,options,container_options", [
    ("plain.mp4", {"bf": "0"}, {}),
    ("faststart.mp4", {"bf": "0"}, {"movflags": "faststart"}),
    ("plain.mov", {"bf": "0"}, {}),
])
def test_sample_tables_give_the_demuxed_pts(tmp_path, name, options, container_options):
    path = _write(tmp_path / name, options=options, container_options=container_options)
    track = read_mp4_track(path)
    assert track is not None and track.first_sample_past_eof() is None
    np.testing.assert_array_equal(np.sort(track.pts), _demuxed_pts(path))
    np.testing.assert_array_equal(probe_video(path).pts, _demuxed_pts(path))


@pytest.mark.parametrize("name,options,container_options", [
    ("bframes.mp4", {"bf": "2"}, {}),  # an edit list shifts the timestamps: FFmpeg's rules apply
    ("fragmented.mp4", {"bf": "0"}, {"movflags": "frag_keyframe+empty_moov"}),
])
def test_files_the_tables_cannot_describe_are_demuxed(tmp_path, name, options, container_options):
    path = _write(tmp_path / name, options=options, container_options=container_options)
    assert read_mp4_track(path) is None
    np.testing.assert_array_equal(probe_video(path).pts, _demuxed_pts(path))


def test_the_fast_path_is_taken_for_plain_mp4(tmp_path, monkeypatch):
    path = _write(tmp_path / "plain.mp4", options={"bf": "0"})
    seen = []
    real = video_mod._index_pts

    def spy(*args):
        seen.append(real(*args))
        return seen[-1]

    monkeypatch.setattr(video_mod, "_index_pts", spy)
    assert video_mod.probe_video(path).n_frames == 40
    assert seen and seen[0] is not None  # the PTS came from the tables: no demux


def test_truncated_media_data_is_a_reject(tmp_path):
    path = _write(tmp_path / "cut.mp4", frames=60, options={"bf": "0"}, container_options={"movflags": "faststart"})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - len(data) // 4])  # moov (at the front) intact, mdat cut short
    with pytest.raises(RejectError) as err:
        probe_video(path)
    assert err.value.reject.reason == "corrupt_container" and "past the end of the file" in err.value.reject.message
    assert err.value.reject.record.startswith("packet ")
