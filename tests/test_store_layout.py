"""The store owns its paths, the video module writes and reads real files, one progress event type,
and the packages' public names resolve (lazily)."""

from __future__ import annotations

import importlib

import numpy as np
import pyarrow as pa
import pytest

from ltdata import video
from ltdata.errors import LtdataError
from ltdata.progress import ProgressEvent, report
from ltdata.store import EpisodeFiles, Store, StoreInfo, atomic_write_parquet


def test_store_paths_stay_inside_the_store(tmp_path):
    store = Store.create(tmp_path / "s", StoreInfo(control_rate_hz=5.0, pipeline={}))
    files = store.episode_files("ep1")
    assert files.root == store.episodes_dir / "ep1"
    assert files.frames("rgb") == files.root / "frames.rgb.parquet" and files.steps.parent == files.root
    assert store.steps_path("ep1") == files.steps and store.frames_path("ep1", "rgb") == files.frames("rgb")
    for path in (store.info_path, store.episodes_path, store.runs_path, store.rejects_path, store.segments_path,
                 store.segments_meta_path, store.segment_labels_path, store.label_index_path, store.proxy_dir,
                 store.latency_cache_path("ep1"), store.ingest_log_path("ep1")):
        assert store.root in path.parents
    for bad in (lambda: store.episode_dir("../x"), lambda: files.frames("a/../../../b"),
                lambda: store.latency_cache_path("../../x"), lambda: store.ingest_log_path("../x")):
        with pytest.raises(LtdataError, match="refusing"):
            bad()


def test_write_episode_is_whole_or_nothing(tmp_path):
    store = Store.create(tmp_path / "s", StoreInfo(control_rate_hz=5.0, pipeline={}))
    table = pa.table({"x": [1, 2]})
    with pytest.raises(RuntimeError):
        with store.write_episode("ep1") as files:
            atomic_write_parquet(files.steps, table)
            raise RuntimeError("killed halfway")
    assert not store.episode_dir("ep1").exists() and list(store.episodes_dir.iterdir()) == []
    with store.write_episode("ep1") as files:
        atomic_write_parquet(files.steps, table)
    with store.write_episode("ep1") as files:  # a re-run replaces the directory whole
        atomic_write_parquet(files.frames("rgb"), table)
    assert sorted(p.name for p in store.episode_dir("ep1").iterdir()) == ["frames.rgb.parquet"]
    assert [p.name for p in store.episodes_dir.iterdir()] == ["ep1"]
    assert isinstance(store.episode_files("ep1"), EpisodeFiles)


def test_video_module_writes_what_it_reads(tmp_path):
    frames = [np.full((16, 32, 3), 40 * i, np.uint8) for i in range(5)]
    path = tmp_path / "v.mp4"
    video.write_rgb_video(path, frames, fps=10)
    with video.open_input(path) as container:
        stream = container.streams.video[0]
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(stream)]
    assert len(decoded) == 5 and decoded[0].shape == (16, 32, 3)
    means = [float(d.mean()) for d in decoded]  # order and content survive the codec (within its rounding)
    assert np.allclose(means, [40 * i for i in range(5)], atol=8), means
    garbage = tmp_path / "bad.mp4"
    garbage.write_bytes(b"not a video at all")
    with pytest.raises(video.FFmpegError):
        video.open_input(garbage)


def test_progress_events():
    seen: list[ProgressEvent] = []
    report(None, "sync", 1)  # no callback: nothing to do
    report(seen.append, "sync", 1, hours=0.5)
    report(seen.append, "proxy", 300, done=300, total=1200)
    assert seen[0] == ProgressEvent("sync", 1, None, None, 0.5) and seen[0].fraction is None
    assert seen[1].fraction == 0.25


@pytest.mark.parametrize("package", ["ltdata", "ltdata.labels", "ltdata.sources", "ltdata.annotate", "ltdata.web"])
def test_public_names_resolve(package):
    module = importlib.import_module(package)
    assert module.__all__
    for name in module.__all__:
        assert getattr(module, name) is not None, name
    with pytest.raises(AttributeError):
        module.no_such_name  # noqa: B018
