"""Files as another recorder writes them: its column names, libx264 B-frames with the moov atom first
or last, frame times from a table or from the PTS, symlinked episode folders; and every cut file a
`corrupt_container` reject that names the video, whichever way it is read."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ltdata.config import apply_overrides, load_pipeline
from ltdata.sources.mp4_index import read_mp4_track
from ltdata.stages.ingest import ingest
from ltdata.store import Store
from tests.support.realstyle import PIPELINE_OVERRIDES, RealStyleSpec, RealStyleTruth, write_episode


def _pipeline(**kw):
    return apply_overrides(load_pipeline("language_table_real"), {**PIPELINE_OVERRIDES, **kw})


def _episode(root: Path, name: str, faststart: bool, frame_table: bool, seed: int = 1) -> tuple[Path, RealStyleTruth]:
    spec = RealStyleSpec(name, duration_s=5.0, seed=seed, width=192, height=108, faststart=faststart,
                         frame_table=frame_table, latency_s=0.1, overlap_s=0.5)
    return root / name, write_episode(root, spec)


LAYOUTS = [(False, True), (True, True), (False, False), (True, False)]
IDS = ["moov-last-table", "moov-first-table", "moov-last-pts", "moov-first-pts"]


@pytest.mark.parametrize("faststart,frame_table", LAYOUTS, ids=IDS)
def test_recorder_files_ingest_with_their_names_and_layouts(tmp_path, faststart, frame_table):
    ep, truth = _episode(tmp_path / "raw", "e", faststart, frame_table)
    moov_first = (ep / "cam0.mp4").read_bytes()[:64].find(b"moov") > 0
    assert moov_first == faststart and read_mp4_track(ep / "cam0.mp4").pts is not None  # B-frames: tables used
    report = ingest(ep.parent, tmp_path / "store", _pipeline(**{"camera.latency": truth.latency_s}), qa_plots=False)
    assert report.episodes == 1, [str(r) for r in report.rejects]
    store = Store.open(tmp_path / "store")
    frames = store.frames("e", "cam0")
    # capture times back within the receive jitter the clock fit removes (exact offset for PTS timing)
    assert np.max(np.abs(frames["capture_ns"].to_numpy() - truth.capture_ns)) < 6_000_000
    d = frames["slot"].to_numpy() - truth.slot
    assert np.all(d == d[0])
    assert set(store.steps("e").column_names) >= {"extra.j1", "extra.j2", "extra.gripper"}  # strings not carried


def test_the_frame_time_column_must_be_named(tmp_path):
    ep, _ = _episode(tmp_path / "raw", "e", False, True)
    columns_only = {"robot_log.columns": PIPELINE_OVERRIDES["robot_log.columns"]}
    pipe = apply_overrides(load_pipeline("language_table_real"), columns_only)
    report = ingest(ep.parent, tmp_path / "store", pipe, qa_plots=False)
    (bad,) = [r for r in report.rejects if r.reason == "missing_column"]
    assert bad.file.endswith("cam0_timestamps.parquet") and "camera.frame_times.columns.receive_time" in bad.message


def test_hardware_times_under_their_own_name_and_unit(tmp_path):
    ep, truth = _episode(tmp_path / "raw", "e", False, True)
    table = pq.read_table(ep / "cam0_timestamps.parquet")
    hw_ms = (truth.capture_ns - truth.capture_ns[0]) / 1e6 + 5000.0  # the camera's own clock, float ms
    pq.write_table(table.append_column("sensor_ms", pa.array(hw_ms)), ep / "cam0_timestamps.parquet")
    pipe = _pipeline(**{"camera.latency": truth.latency_s, "camera.frame_times.columns.hardware_time": "sensor_ms",
                        "camera.frame_times.hardware_unit": "ms"})
    ingest(ep.parent, tmp_path / "store", pipe, qa_plots=False)
    meta = Store.open(tmp_path / "store").episode_meta("e")
    assert meta["cameras"]["cam0"]["clock"]["source"] == "hardware"


@pytest.mark.parametrize("faststart,frame_table", LAYOUTS, ids=IDS)
def test_a_cut_video_is_a_corrupt_container_whatever_the_layout(tmp_path, faststart, frame_table):
    ep, truth = _episode(tmp_path / "raw", "e", faststart, frame_table)
    video = ep / "cam0.mp4"
    data = video.read_bytes()
    video.write_bytes(data[: int(len(data) * 0.6)])
    report = ingest(ep.parent, tmp_path / "store", _pipeline(**{"camera.latency": 0.1}), qa_plots=False)
    assert report.episodes == 0
    (bad,) = [r for r in report.rejects if r.file.endswith("manifest.json") is False]
    assert bad.reason == "corrupt_container" and bad.file == str(video), str(bad)  # never blamed on the table


def test_symlinked_episode_folders_are_followed_once(tmp_path):
    elsewhere = tmp_path / "elsewhere"
    ep, truth = _episode(elsewhere, "linked", False, True)
    raw = tmp_path / "raw"
    raw.mkdir()
    os.symlink(ep, raw / "linked")
    os.symlink(raw, raw / "loop")  # a cycle: visited once, never followed forever
    os.symlink(ep, raw / "again")  # the same folder twice: one episode
    report = ingest(raw, tmp_path / "store", _pipeline(**{"camera.latency": truth.latency_s}), qa_plots=False)
    assert report.episodes == 1 and Store.open(tmp_path / "store").episode_ids() == ["linked"]
    assert not [r for r in report.rejects if r.reason == "duplicate_episode"]


def test_a_partial_overlap_of_camera_and_robot_log(tmp_path):
    """Camera and robot log start and stop up to 1 s apart: the grid covers only what both cover."""
    spec = RealStyleSpec("o", duration_s=6.0, seed=9, width=192, height=108, overlap_s=1.0)
    truth = write_episode(tmp_path / "raw", spec)
    pipe = _pipeline(**{"camera.latency": truth.latency_s})
    report = ingest(tmp_path / "raw", tmp_path / "store", pipe, qa_plots=False)
    assert report.episodes == 1
    store = Store.open(tmp_path / "store")
    ticks = store.steps("o")["time_ns"].to_numpy()
    log = pq.read_table(tmp_path / "raw" / "o" / "arm_state.parquet")["stamp_ns"].to_numpy()
    captures = truth.capture_ns
    assert ticks[0] >= max(log[0], captures[0] - 3_000_000)
    assert ticks[-1] <= min(log[-1], captures[-1] + 70_000_000)  # a tick may take a frame up to two periods old
    shared_s = (min(log[-1], captures[-1]) - max(log[0], captures[0])) / 1e9
    assert store.episodes()["n_steps"].to_pylist()[0] >= int(shared_s * 5) - 1
