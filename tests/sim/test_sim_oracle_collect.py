"""`ltdata collect --sim --policy oracle`: evaluator scenes, one label per success, commands on the tick grid."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from ltdata.config import apply_overrides, load_pipeline
from ltdata.errors import LtdataError
from ltdata.labels.readers import read_label_file
from ltdata.sim.collect import LABELS_DIR, RAW_DIR, CollectConfig, CollectTruth, success_agreement
from ltdata.sim.env import EnvConfig, LanguageTableEnv
from ltdata.sim.evaluate import episode_seed
from ltdata.sim.oracle_collect import OracleCollectConfig, block_columns, collect_oracle
from ltdata.stages.ingest import ingest
from ltdata.store import Store

LATENCY = 0.13
CFG = OracleCollectConfig(families=("block2block", "block2absolutelocation"), episodes=1,
                          recorder=CollectConfig(block_set="BLOCK_4", latency_s=LATENCY, seed=5))


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("oracle") / "sim"
    report = collect_oracle(out, CFG)
    assert [e.success for e in report.episodes] == [True, True]
    return out


def _episode(out: Path, family: str) -> Path:
    return out / RAW_DIR / f"oracle-s5-{family}-e0000"


def test_scene_and_instruction_are_the_evaluators(collected):
    """Episode i of a family is evaluation episode i (same seed): same board, same instruction."""
    for fam in CFG.families:
        sim = json.loads((_episode(collected, fam) / "manifest.json").read_text())["extra"]["sim"]
        env = LanguageTableEnv(EnvConfig("BLOCK_4", 10.0, None, "none"))
        try:
            env.reset(seed=episode_seed(5, fam, 0), options={"family": fam})
            assert sim["seed"] == episode_seed(5, fam, 0) and sim["instruction"] == env.instruction
            np.testing.assert_array_equal(np.asarray(sim["scene"]["block_pose"]), env.layout().block_pose)
            assert sim["condition"]["family"] == fam and sim["success"] is True
        finally:
            env.close()


def test_raw_episode_labels_and_truth(collected):
    ep = _episode(collected, "block2block")
    truth = CollectTruth.load(ep)
    meta = json.loads((ep / "truth.json").read_text())
    log = pq.read_table(ep / "robot.parquet")
    t = log.column("time").to_numpy()
    assert np.all(np.diff(t) > 0) and {*block_columns(0), *block_columns(3), "joint_6"} <= set(log.column_names)
    # ticks on whole 100 ms of the host clock; each command logged 1 us after its tick
    first = meta["first_tick_substep"]
    ticks = truth.substep_ns[first::meta["substeps_per_step"]]
    assert np.all(ticks % 100_000_000 == 0) and np.isin(ticks[: len(meta["oracle_actions"])] + 1000, t).all()
    # the recorded block columns are the true block positions
    rows = np.isin(t, truth.substep_ns)
    k = np.searchsorted(truth.substep_ns, t[rows])
    np.testing.assert_allclose(log.column("block2_y").to_numpy()[rows], truth.block_xy[k, 2, 1], atol=1e-12)
    # one label: the instruction from the first frame to the first frame >= half a period after success
    lf = read_label_file(collected / LABELS_DIR / f"{ep.name}.csv")
    row = lf.labels.to_pylist()[0]
    assert lf.labels.num_rows == 1 and row["instruction_raw"] == meta["sim"]["instruction"] and row["start"] == 0
    end_substep = truth.capture_substep[int(row["end"])]
    success_substep = meta["labels"][0]["end_substep"]
    assert success_substep + 12 <= end_substep < success_substep + 12 + 3 * 8
    assert success_agreement(truth) == (1, 1)
    assert len(meta["oracle_actions"]) == meta["sim"]["steps"] > 0


def test_ingested_actions_are_the_oracles_own(collected, tmp_path):
    """Ingest at the true latency: one step per oracle command, action k = the command of tick k, exactly."""
    pipe = apply_overrides(load_pipeline("language_table_sim"), {"camera.latency": LATENCY})
    ingest(collected / RAW_DIR, tmp_path / "store", pipe, qa_plots=False)
    store = Store.open(tmp_path / "store")
    for fam in CFG.families:
        ep = _episode(collected, fam)
        meta = json.loads((ep / "truth.json").read_text())
        steps = store.steps(ep.name)
        first = meta["epoch_ns"] + round(meta["first_tick_substep"] / 240 * 1e9)
        assert steps.column("time_ns").to_numpy()[0] == first
        actions = np.stack(steps.column("action").to_numpy(zero_copy_only=False))
        want = np.asarray(meta["oracle_actions"])
        np.testing.assert_allclose(actions[: len(want)], want, atol=1e-12)
        assert np.abs(actions[len(want):]).max() < 1e-12  # the oracle let go after success


def test_failures_are_kept_out_of_the_labels_unless_asked(tmp_path):
    cfg = OracleCollectConfig(families=("block2block",), episodes=1, max_steps=2,
                              recorder=CollectConfig(block_set="BLOCK_4", seed=5))
    out = tmp_path / "sim"
    (ep,) = collect_oracle(out, cfg).episodes
    assert not ep.success and ep.steps == 2 and not ep.labelled
    assert not (out / LABELS_DIR / f"{ep.episode_id}.csv").exists()
    assert (out / RAW_DIR / ep.episode_id / "manifest.json").exists()
    (ep2,) = collect_oracle(out, cfg).episodes
    assert ep2.resumed
    from dataclasses import replace

    (ep3,) = collect_oracle(out, replace(cfg, keep_failures=True)).episodes
    assert ep3.labelled and not ep3.resumed
    truth = CollectTruth.load(out / RAW_DIR / ep.episode_id)
    assert truth.labels[0]["success"] is False and success_agreement(truth) == (1, 1)


def test_bad_settings_are_refused(tmp_path):
    with pytest.raises(LtdataError, match="unknown task family"):
        OracleCollectConfig(families=("nope",)).validate()
    with pytest.raises(LtdataError, match="at least 1"):
        OracleCollectConfig(episodes=0).validate()
    from cli.main import app

    res = CliRunner().invoke(app, ["collect", "--sim", "--policy", "oracle", "--minutes", "3", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "--minutes" in res.output
    res = CliRunner().invoke(app, ["collect", "--sim", "--families", "separate", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "--families" in res.output
    res = CliRunner().invoke(app, ["collect", "--sim", "--policy", "nope", "--out", str(tmp_path)])
    assert res.exit_code == 2
    res = CliRunner().invoke(app, ["collect", "--sim", "--action-noise", "0.003", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "--action-noise" in res.output  # an oracle option, not play's
    res = CliRunner().invoke(app, ["collect", "--sim", "--policy", "oracle", "--rollouts", "2", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "--rollouts 2" in res.output  # repeats without noise: the same demonstration


def test_action_noise_moves_the_arm_off_path_and_labels_the_oracles_corrections(collected, tmp_path):
    """DART-style noise: the arm executes noisy commands (another path than the noise-free demonstration),
    while the robot log's commanded target, so ingest's action k, is the oracle's command from the
    (perturbed) state of tick k, and the executed target is logged beside it."""
    from dataclasses import replace

    from ltdata.sim.oracle import next_target
    from ltdata.sim.state import SimState

    cfg = replace(CFG, families=("block2block",), action_noise=0.004, rollouts=2)
    out = tmp_path / "sim"
    report = collect_oracle(out, cfg)
    assert [e.episode_id for e in report.episodes] == [f"oracle-s5-block2block-e0000-r0{r}" for r in range(2)]
    ep = out / RAW_DIR / report.episodes[0].episode_id
    meta, truth, clean = json.loads((ep / "truth.json").read_text()), CollectTruth.load(ep), CollectTruth.load(
        _episode(collected, "block2block"))
    labels, executed = np.asarray(meta["oracle_actions"]), np.asarray(meta["executed_actions"])
    assert meta["sim"]["action_noise"] == 0.004 and labels.shape == executed.shape
    assert 0.002 < np.std(executed - labels) < 0.006  # the noise, drawn per command
    n = min(len(truth.target), len(clean.target))
    assert np.abs(truth.target[:n] - clean.target[:n]).max() > 0.003  # another executed path
    env = LanguageTableEnv(EnvConfig("BLOCK_4", 10.0, None, "none", mode="parity"))
    try:
        env.reset(seed=episode_seed(5, "block2block", 0), options={"family": "block2block"})
        task, blocks = env.task, env.blocks
    finally:
        env.close()
    first, per = meta["first_tick_substep"], meta["substeps_per_step"]
    for k, label in enumerate(labels):  # each label: the oracle's command from the state the arm was in
        s = first + k * per
        state = SimState(blocks, truth.block_xy[s], truth.block_yaw[s], truth.effector[s], truth.target[s - 1])
        want = np.clip(next_target(task, state, 10.0) - state.target_xy, -0.1, 0.1)
        np.testing.assert_allclose(label, want, atol=1e-12)
        np.testing.assert_allclose(truth.target[s] - truth.target[s - 1], executed[k], atol=1e-12)
    pipe = apply_overrides(load_pipeline("language_table_sim"), {"camera.latency": LATENCY})
    ingest(out / RAW_DIR, tmp_path / "store", pipe, qa_plots=False)
    steps = Store.open(tmp_path / "store").steps(ep.name)
    actions = np.stack(steps.column("action").to_numpy(zero_copy_only=False))
    np.testing.assert_allclose(actions[: len(labels)], labels, atol=1e-12)  # the dataset's actions: the labels
    log = pq.read_table(ep / "robot.parquet")
    ticks = np.isin(log.column("time").to_numpy(), truth.substep_ns[first::per])
    np.testing.assert_allclose(log.column("executed_target_x").to_numpy()[ticks][: len(labels)],
                               truth.target[first - 1::per, 0][: len(labels)], atol=1e-12)
    with pytest.raises(LtdataError, match="--rollouts"):
        replace(CFG, rollouts=2).validate()
