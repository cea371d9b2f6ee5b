"""Ingest against ground truth: frame choice, interpolation, actions, runs, latency."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from ltdata import schema
from ltdata.config import apply_overrides, load_pipeline
from ltdata.stages.ingest import ingest
from ltdata.store import Store
from ltdata.sync.align import choose_frames, hold
from tests.support.frame_truth import frame_ok
from tests.support.pipelines import small_pipeline


def test_configured_latency_matches_truth(raw_corpus, tmp_path):
    raw, truths = raw_corpus
    pipe = small_pipeline()
    # Give each episode its true latency through a per-run config: ingest them one by one.
    for ep_dir, truth in zip(sorted(p for p in raw.iterdir() if p.is_dir()), truths):
        pipe_ep = small_pipeline(**{"camera.latency": truth.latency_s})
        report = ingest(ep_dir, tmp_path / "store", pipe_ep, qa_plots=False)
        assert report.episodes == 1
        store = Store.open(tmp_path / "store")
        eid = ep_dir.name
        steps = store.steps(eid)
        ticks = steps.column("time_ns").to_numpy()
        # ticks on the 5 Hz grid, shifted (real pipeline: tick_phase "robust") by under a frame period
        shift = store.episode_meta(eid)["tick_shift_ns"]
        assert 0 <= shift < 1e9 / pipe.camera.rate_hz
        assert np.all((ticks - shift) % pipe.control_period_ns == 0)
        frame = steps.column(schema.frame_index_col("main")).to_numpy()
        wrong = ~frame_ok(truth.capture_ns, ticks, frame)
        assert not wrong.any(), f"{eid}: {wrong.sum()} ticks picked the wrong frame"
        # measured state: linear interpolation of the 100 Hz log (truth is the continuous path)
        eff = np.stack(steps.column(schema.EFFECTOR.store).to_numpy(zero_copy_only=False))
        assert np.max(np.abs(eff - truth.effector_at(ticks))) < 2e-3
        # commanded target: zero-order hold of the logged commands; action = next - current
        log = pq.read_table(ep_dir / "robot.parquet")
        t_log = log.column("time").to_numpy()
        tgt_log = np.stack([log.column("target_x").to_numpy(), log.column("target_y").to_numpy()], 1)
        tgt = np.stack(steps.column(schema.EFFECTOR_TARGET.store).to_numpy(zero_copy_only=False))
        np.testing.assert_array_equal(tgt, hold(t_log, tgt_log, ticks))
        act = np.stack(steps.column(schema.ACTION.store).to_numpy(zero_copy_only=False))
        np.testing.assert_array_equal(act, hold(t_log, tgt_log, ticks + pipe.control_period_ns) - tgt)
        # every frame of the video is in the frame table, capture = clock - latency
        frames = store.frames(eid, "main")
        assert frames.num_rows == truth.capture_ns.size
        cap = frames.column("capture_ns").to_numpy()
        assert np.max(np.abs(cap - truth.capture_ns)) < 3_000_000  # clock fit removes the 5 ms jitter


def test_auto_latency_recovers_truth(latency_corpus, tmp_path):
    raw, truths = latency_corpus
    pipe = apply_overrides(load_pipeline("language_table_real"), {"camera.latency": "auto"})
    report = ingest(raw, tmp_path / "store", pipe, qa_plots=True)
    assert report.episodes == 3
    store = Store.open(tmp_path / "store")
    rows = store.episodes().to_pylist()
    for row, truth in zip(rows, truths):
        assert row["latency_method"] in ("estimated", "aggregate")
        assert abs(row["latency_s"] - truth.latency_s) < 0.010, (row["episode_id"], row["latency_s"], truth.latency_s)
        assert (store.episode_dir(row["episode_id"]) / "sync_qa.png").stat().st_size > 1000


def test_choose_frames_latest_and_nearest():
    cap = np.array([0, 100, 200, 300], np.int64)
    ticks = np.array([-5, 0, 99, 160, 310], np.int64)
    np.testing.assert_array_equal(choose_frames(cap, ticks, "latest"), [-1, 0, 0, 1, 3])
    np.testing.assert_array_equal(choose_frames(cap, ticks, "nearest"), [0, 0, 1, 2, 3])


def test_one_dropped_frame_before_a_tick_is_not_a_gap(make_episode, tmp_path):
    """language_table_real tolerates two frame periods (as the sim pipeline): a lone drop keeps the run."""
    ep, _ = make_episode("drops", duration_s=12.0, drop_rate=0.08, seed=2)
    one_period_pipe = small_pipeline(**{"sync.frame_tolerance_s": 1 / 30})
    one_period = ingest(ep.parent, tmp_path / "one", one_period_pipe, qa_plots=False)
    default = ingest(ep.parent, tmp_path / "two", small_pipeline(), qa_plots=False)
    assert [r for r in one_period.rejects if r.reason == "frame_gap"]  # the old default lost these steps
    assert not [r for r in default.rejects if r.reason == "frame_gap"]
    meta = Store.open(tmp_path / "two").episode_meta("drops")
    assert meta["cameras"]["main"]["frame_tolerance_ns"] == round(2e9 / 30) and meta["counts"]["runs"] == 1


def test_strict_fails_on_rejected_episodes_only(make_episode, tmp_path):
    import ltdata
    from ltdata.errors import StrictError

    ep, _ = make_episode("a_gaps", duration_s=8.0, camera_dropouts=((3.0, 3.8),), drop_rate=0.0)
    (ep.parent / "notes").mkdir()  # a folder beside the episodes: a warning, never an error
    report = ingest(ep.parent, tmp_path / "strict", small_pipeline(), strict=True, qa_plots=False)
    assert report.episodes == 1 and {"frame_gap", "not_an_episode"} <= {r.reason for r in report.rejects}
    with pytest.raises(StrictError, match="--strict-ticks: .*frame_gap"):
        ingest(ep.parent, tmp_path / "ticks", small_pipeline(), strict_ticks=True, qa_plots=False)
    assert len(ltdata.load(tmp_path / "ticks")) == 2  # the episode done is in the store, which opens
    bad, _ = make_episode("b_bad", seed=3)
    (bad / "main.mp4").unlink()
    with pytest.raises(StrictError, match="missing_file.*1 episode"):
        ingest(ep.parent, tmp_path / "fail", small_pipeline(), strict=True, qa_plots=False)
    assert Store.open(tmp_path / "fail").episode_ids() == ["a_gaps"]
    assert len(ltdata.load(tmp_path / "fail")) == 2  # two runs of the episode finished before the failure
