"""The evaluator: oracle sanity, determinism across worker counts, SPL, the policy checks, the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from ltdata.errors import LtdataError
from ltdata.policy.protocol import Policy, RateMismatchError
from ltdata.schema import EFFECTOR_TARGET, SIM_RGB
from ltdata.sim.evaluate import EvalConfig, EvalEpisode, bootstrap_interval, evaluate, wilson_interval


class StandStill:
    """A small Policy of our own: never moves; optionally at the wrong rate or reading `rgb`."""

    def __init__(self, rate: float = 10.0, keys: tuple[str, ...] = (EFFECTOR_TARGET.sim,)):
        self.control_rate_hz = rate
        self.image_size = (180, 320)
        self.observation_keys = keys
        self.seen: list[set[str]] = []

    def reset(self, instruction: str) -> None:
        assert instruction

    def set_instruction(self, text: str) -> None:
        pass

    def act(self, observation):
        self.seen.append(set(observation))
        return np.zeros(2, np.float32)


def still(env, seed):
    return StandStill()


def still_5hz(env, seed):
    return StandStill(rate=5.0)


def test_custom_policy_follows_protocol():
    assert isinstance(StandStill(), Policy)
    policy = StandStill(keys=(SIM_RGB, EFFECTOR_TARGET.sim))
    report = evaluate(EvalConfig(families=("block2block",), episodes=1, max_steps=3),
                      policy_factory=lambda env, seed: policy)
    assert report.families[0].successes == 0 and report.episodes[0].steps == 3
    assert report.episodes[0].path_length == 0.0
    assert policy.seen and all(s == {SIM_RGB, EFFECTOR_TARGET.sim} for s in policy.seen)  # only what it asked for


def test_rate_mismatch_is_refused():
    with pytest.raises(RateMismatchError, match="5 Hz"):
        evaluate(EvalConfig(families=("block2block",), episodes=1, max_steps=2), policy_factory=still_5hz)
    with pytest.raises(LtdataError, match="neither"):
        evaluate(EvalConfig(policy="/no/such/checkpoint.pt", families=("block2block",), episodes=1))


def test_oracle_on_fixed_seeds():
    cfg = EvalConfig(policy="oracle", families=("block2block", "block2relativelocation", "point2block"), episodes=3,
                     max_steps=120)
    report = evaluate(cfg)
    for fam in report.families:
        assert fam.success_rate == 1.0, fam
        assert 0 < fam.spl <= 1
    for e in report.episodes:
        assert e.path_length >= e.shortest_path > 0


def test_same_seed_same_numbers_whatever_workers():
    cfg = EvalConfig(policy="random", families=("block2block", "point2block"), episodes=2, max_steps=25, seed=7)
    one = evaluate(cfg)
    two = evaluate(EvalConfig(**{**cfg.__dict__, "workers": 2}))
    assert [e.__dict__ for e in one.episodes] == [e.__dict__ for e in two.episodes]
    assert one.families == two.families
    other = evaluate(EvalConfig(**{**cfg.__dict__, "seed": 8}))
    assert [e.condition for e in other.episodes] != [e.condition for e in one.episodes]


def test_statistics():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert wilson_interval(0, 50)[0] == 0.0
    v = np.array([0.0, 1.0] * 20)
    a, b = bootstrap_interval(v, seed=1)
    assert a < 0.5 < b and (a, b) == bootstrap_interval(v, seed=1)
    win = EvalEpisode("block2block", 0, 0, "c", "t", True, 10, path_length=0.5, shortest_path=0.4)
    assert win.spl == pytest.approx(0.8)
    assert EvalEpisode("block2block", 0, 0, "c", "t", False, 10, 0.5, 0.4).spl == 0.0
    # A path shorter than l (cannot happen for a true lower bound) counts as 1, never above.
    assert EvalEpisode("block2block", 0, 0, "c", "t", True, 10, 0.3, 0.4).spl == 1.0


def test_cli_eval_and_conditions(tmp_path):
    from ltdata_cli.main import app

    runner = CliRunner()
    res = runner.invoke(app, ["eval", "--list-conditions"])
    assert res.exit_code == 0 and len(res.stdout.strip().splitlines()) == 696
    out = tmp_path / "report.json"
    res = runner.invoke(app, ["eval", "--policy", "oracle", "--families", "point2block", "--episodes", "2",
                              "--max-steps", "10",
                              "--json", "--out", str(out), "--video-dir", str(tmp_path / "videos")])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["families"][0]["successes"] == 2
    full = json.loads(out.read_text())
    assert len(full["episodes"]) == 2 and full["episodes"][0]["video"].endswith(".mp4")
    assert (tmp_path / "videos" / "point2block_000.mp4").stat().st_size > 1000
    res = runner.invoke(app, ["eval", "--families", "nope"])
    assert res.exit_code == 2 and "unknown task family" in res.output
