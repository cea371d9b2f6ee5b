"""`ltdata replay`: oracle episodes through collect -> ingest -> relabel-join -> publish replay as recorded,
and a defect in the actions (one tick off) shows as a large error and a changed verdict."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from ltdata.errors import LtdataError
from ltdata.sim.collect import RAW_DIR, CollectConfig
from ltdata.sim.demonstrations import oracle_dataset
from ltdata.sim.env import EnvConfig, LanguageTableEnv
from ltdata.sim.evaluate import EvalConfig, evaluate, start_episode
from ltdata.sim.oracle_collect import OracleCollectConfig
from ltdata.sim.recorder import TRUTH_ARRAYS
from ltdata.sim.replay import load_jobs, replay_dataset, replay_episode, replay_png

LATENCY = 0.08
CFG = OracleCollectConfig(families=("block2block",), episodes=2,
                          recorder=CollectConfig(block_set="BLOCK_4", latency_s=LATENCY, seed=3))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return oracle_dataset(tmp_path_factory.mktemp("replay"), CFG, latency=LATENCY)


def test_oracle_episodes_replay_as_recorded(dataset, tmp_path):
    report = replay_dataset(dataset)
    assert [e.skipped for e in report.episodes] == [None, None]
    for e in report.episodes:
        assert e.recorded_success is True and e.replayed_success is True and e.reset == "seed"
        assert e.max_target_error_m < 1e-6  # the commanded target: the actions' sum, float32 only
        assert e.max_block_error_m < 1e-3 and e.max_effector_error_m < 1e-3
    s = report.summary()
    assert s["success_agreement"] == 1.0 and s["replayed"] == 2
    png = replay_png(report.worst(), tmp_path / "worst.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_actions_one_tick_late_are_caught(dataset):
    """The check can fail: the same episode with its actions shifted by one step (an off-by-one in sync)."""
    _, jobs = load_jobs(dataset, None)
    for job in jobs:
        late = np.concatenate([np.zeros((1, 2)), job.actions[:-1]])
        bad = replay_episode(replace(job, actions=late))
        assert bad.max_target_error_m > 5e-3  # a whole step of the commanded path
        good = replay_episode(job)
        assert bad.max_block_error_m > 100 * max(good.max_block_error_m, 1e-5)


def test_the_evaluator_starts_where_the_demonstrations_start(dataset):
    """`ltdata eval` on a demonstration's seed poses the policy the exact state of the demonstration's first
    step (the recorder's float64 ground truth at that tick), after the same lead-in: evaluating on the
    training seeds means the same start. The reset state alone differs (the lead-in moves the world by um)."""
    _, jobs = load_jobs(dataset, None)
    for job in jobs:
        truth = np.load(dataset.parent / "sim" / RAW_DIR / job.source / TRUTH_ARRAYS)
        first = int(np.searchsorted(truth["substep_ns"], job.first_tick_ns))
        assert truth["substep_ns"][first] == job.first_tick_ns and first > 0
        env = LanguageTableEnv(EnvConfig(job.sim["block_set"], float(job.fps), None, "none", mode=job.sim["mode"]))
        try:
            start_episode(env, job.sim["seed"], job.sim["family"])
            s = env.state()
        finally:
            env.close()
        for name, now in (("effector", s.effector_xy), ("block_xy", s.block_xy), ("block_yaw", s.block_yaw)):
            np.testing.assert_allclose(now, truth[name][first], rtol=0, atol=1e-12, err_msg=name)
        moved = [np.abs(truth[k][first] - truth[k][0]).max() for k in ("effector", "block_xy", "block_yaw")]
        assert max(moved) > 1e-9  # so starting at the reset state would have failed this test
        try:  # a robustness check's delayed start: the same uncommanded world 3 substeps later (um apart)
            start_episode(env := LanguageTableEnv(env.config), job.sim["seed"], job.sim["family"], delay_substeps=3)
            later = env.state()
        finally:
            env.close()
        assert later.time_s > s.time_s
        assert np.abs(later.effector_xy - s.effector_xy).max() < 1e-4
        assert np.abs(later.block_xy - s.block_xy).max() < 1e-4
    with pytest.raises(LtdataError, match="start_delay_substeps"):
        evaluate(EvalConfig(episodes=1, start_delay_substeps=-1))


def test_noisy_demonstrations_are_skipped_with_the_reason(dataset):
    """An episode collected with action noise holds the oracle's commands, not the executed ones: not replayed."""
    _, jobs = load_jobs(dataset, 1)
    res = replay_episode(replace(jobs[0], sim={**jobs[0].sim, "action_noise": 0.003}))
    assert res.skipped and "action noise" in res.skipped and not res.agrees
    assert replay_episode(jobs[0]).skipped is None


def test_replay_cli(dataset, tmp_path):
    from cli.main import app

    png = tmp_path / "w.png"
    res = CliRunner().invoke(app, ["replay", str(dataset), "--episodes", "1", "--png", str(png), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["summary"]["replayed"] == 1 and doc["summary"]["success_agreement"] == 1.0 and png.exists()
    res = CliRunner().invoke(app, ["replay", str(tmp_path / "nope")])
    assert res.exit_code == 3 and "no meta/info.json" in res.output
