"""Gaps split runs; resume, idempotency, fingerprints and worker-count independence."""

from __future__ import annotations

import hashlib
import json
import re
import shutil

import numpy as np
import pyarrow.parquet as pq

from ltdata.executor import LocalExecutor
from ltdata.stages.ingest import ingest
from ltdata.store import Store
from tests.support.pipelines import small_pipeline


def test_camera_dropout_splits_runs(make_episode, tmp_path):
    ep, truth = make_episode("gap", duration_s=8.0, camera_dropouts=((3.0, 3.8),), drop_rate=0.0)
    report = ingest(ep.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    store = Store.open(tmp_path / "store")
    steps = store.steps("gap")
    assert store.episodes()["n_runs"].to_pylist() == [2]
    runs = steps["run"].to_numpy()
    ticks = steps["tick"].to_numpy()
    # inside a run ticks are consecutive; between the runs at least one tick is missing
    for r in (0, 1):
        assert np.all(np.diff(ticks[runs == r]) == 1)
    assert ticks[runs == 1][0] - ticks[runs == 0][-1] > 1
    gaps = [r for r in report.rejects if r.reason == "frame_gap"]
    assert gaps and all(r.record.startswith("tick ") for r in gaps)
    # every grid tick is a step, or a reject
    meta = store.episode_meta("gap")
    assert meta["counts"]["grid_ticks"] - 1 == steps.num_rows + len(gaps)
    # no chosen frame is older than one camera period
    assert steps["main.offset_ns"].to_numpy().max() <= meta["cameras"]["main"]["frame_tolerance_ns"]


def test_robot_log_gap_splits_runs(make_episode, tmp_path):
    ep, _ = make_episode("rgap", duration_s=8.0, drop_rate=0.0)
    t = pq.read_table(ep / "robot.parquet")
    times = (t["time"].to_numpy() - t["time"].to_numpy()[0]) / 1e9
    pq.write_table(t.filter(~((times > 4.0) & (times < 4.5))), ep / "robot.parquet")
    report = ingest(ep.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    store = Store.open(tmp_path / "store")
    assert store.episodes()["n_runs"].to_pylist() == [2]
    gaps = [r for r in report.rejects if r.reason == "robot_gap"]
    assert gaps
    for r in gaps:  # times are seconds from the episode's start, never epoch nanoseconds
        at = [float(m) for m in re.findall(r"t=(\d+\.\d+) s", f"{r.record} {r.message}")]
        assert len(at) == 2 and all(3.5 < a < 5.0 for a in at), str(r)
        assert not re.search(r"\d{12,}", str(r)), str(r)
    steps = store.steps("rgap")
    t_steps = (steps["time_ns"].to_numpy() - t["time"].to_numpy()[0]) / 1e9
    # no step's state or action is interpolated across the hole
    assert not np.any((t_steps > 3.8) & (t_steps < 4.5))


def _tree_digest(root):
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and "ingest_log" not in p.parts:
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def test_workers_and_reruns_give_identical_stores(raw_corpus, tmp_path):
    raw, _ = raw_corpus
    pipe = small_pipeline()
    one = ingest(raw, tmp_path / "one", pipe, executor=LocalExecutor(1))
    two = ingest(raw, tmp_path / "two", pipe, executor=LocalExecutor(2))
    assert one.summary()["steps"] == two.summary()["steps"]
    d1, d2 = _tree_digest(tmp_path / "one"), _tree_digest(tmp_path / "two")
    d1.pop("store.json"), d2.pop("store.json")
    # paths inside differ only by the store root; compare the step/frame tables and the tables
    for key in d1:
        if key.endswith(".parquet") and key not in ("episodes.parquet",):
            assert d1[key] == d2[key], key
    again = ingest(raw, tmp_path / "one", pipe)
    assert again.resumed == 3
    assert _tree_digest(tmp_path / "one") == d1 | {"store.json": _tree_digest(tmp_path / "one")["store.json"]}


def test_resume_after_crash_and_redo_after_change(raw_corpus, tmp_path):
    raw, _ = raw_corpus
    pipe = small_pipeline()
    ingest(raw, tmp_path / "s", pipe, qa_plots=False)
    store = Store.open(tmp_path / "s")
    before = store.steps("ep0001").to_pylist()
    # a crash mid-episode leaves a temp dir and no result; the re-run finishes the job
    shutil.rmtree(store.episode_dir("ep0001"))
    (store.root / "ingest_log" / "ep0001.json").unlink()
    (store.root / "episodes" / ".ep0001.tmp-garbage").mkdir()
    report = ingest(raw, tmp_path / "s", pipe, qa_plots=False)
    assert report.resumed == 2 and report.episodes == 3
    assert store.steps("ep0001").to_pylist() == before
    # a config change redoes the work
    other = small_pipeline(**{"sync.control_rate_hz": 5.0, "sync.frame_choice": "nearest"})
    changed = ingest(raw, tmp_path / "s", other, qa_plots=False)
    assert changed.resumed == 0
    # an input change redoes that episode only
    f = raw / "ep0002" / "manifest.json"
    saved = f.read_text()
    try:
        m = json.loads(saved)
        m["operator"] = "someone else"
        f.write_text(json.dumps(m))
        again = ingest(raw, tmp_path / "s", small_pipeline(**{"sync.frame_choice": "nearest"}), qa_plots=False)
        assert again.resumed == 2
    finally:
        f.write_text(saved)


def test_store_refuses_other_control_rate(raw_corpus, tmp_path):
    import pytest

    from ltdata.errors import LtdataError

    raw, _ = raw_corpus
    ingest(raw / "ep0000", tmp_path / "s", small_pipeline(), qa_plots=False)
    with pytest.raises(LtdataError, match="5.0 Hz"):
        ingest(raw / "ep0001", tmp_path / "s", small_pipeline(**{"sync.control_rate_hz": 10.0}), qa_plots=False)
    # a second raw dir adds to the store without dropping the first
    ingest(raw / "ep0001", tmp_path / "s", small_pipeline(), qa_plots=False)
    assert Store.open(tmp_path / "s").episode_ids() == ["ep0000", "ep0001"]
