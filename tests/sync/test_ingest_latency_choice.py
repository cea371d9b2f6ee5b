"""Which camera latency an episode gets: its own confident estimate, the aggregate of the confident
estimates of its robot and camera, or the default with a reason (pure rules, no media)."""

from __future__ import annotations

import numpy as np
import pytest

from ltdata.stages.ingest import aggregate_latency, choose_latencies

MAX_SE = 0.005


def _est(eid: str, robot: str, latency: float | None, stderr: float | None, confident: bool,
         camera: str = "main") -> dict:
    return {"episode_id": eid, "robot_id": robot,
            "cameras": {camera: {"latency_s": latency, "stderr_s": stderr, "confident": confident, "why": "test"}}}


def test_a_confident_own_estimate_is_never_replaced():
    # the case: an accurate own estimate (236 ms) must not give way to what others say (137-140 ms)
    ests = [_est("a", "r", 0.236, 0.002, True), _est("b", "r", 0.137, 0.001, True), _est("c", "r", 0.140, 0.001, True)]
    chosen = choose_latencies(ests, 0.08, MAX_SE)
    assert (chosen["a"]["main"].method, chosen["a"]["main"].latency_s) == ("estimated", 0.236)
    assert chosen["a"]["main"].stderr_s == 0.002 and "own estimate" in chosen["a"]["main"].why


def test_the_aggregate_pools_only_confident_episodes_of_the_same_robot_and_camera():
    ests = [
        _est("a", "r", 0.081, 0.002, True), _est("b", "r", 0.083, 0.002, True),  # consistent: no widening
        _est("c", "r", 0.300, 0.020, False),  # not confident: gets the aggregate, never enters it
        _est("d", "r", None, None, False),  # no estimate at all
        _est("e", "other", 0.200, 0.001, True),  # another robot
        _est("f", "r", 0.500, 0.001, True, camera="side"),  # another camera of the same robot
    ]
    chosen = choose_latencies(ests, 0.08, MAX_SE)
    for eid in ("c", "d"):
        c = chosen[eid]["main"]
        assert c.method == "aggregate" and c.latency_s == pytest.approx(0.082)
        assert c.stderr_s == pytest.approx(0.002 / np.sqrt(2)) and "2 confident episode(s)" in c.why
    assert chosen["c"]["main"].estimate_s == 0.300  # the own estimate is kept for the record


def test_nothing_confident_falls_back_to_the_default_and_says_why():
    ests = [_est("a", "r", 0.150, 0.030, False), _est("b", "r", 0.110, 0.040, False)]
    chosen = choose_latencies(ests, 0.08, MAX_SE)
    for eid in ("a", "b"):
        c = chosen[eid]["main"]
        assert (c.method, c.latency_s, c.stderr_s) == ("fallback", 0.08, None)
        assert "no confident episode of robot r camera main" in c.why


def test_confident_estimates_that_disagree_give_no_aggregate():
    """Two confident episodes 120 ms apart cannot share one latency: the Birge ratio widens the
    aggregate's standard error past the limit, and a third episode falls back instead."""
    ests = [_est("a", "r", 0.080, 0.001, True), _est("b", "r", 0.200, 0.001, True), _est("c", "r", 0.1, 0.05, False)]
    chosen = choose_latencies(ests, 0.08, MAX_SE)
    assert chosen["c"]["main"].method == "fallback" and "standard error of 60.0 ms" in chosen["c"]["main"].why
    assert {chosen[e]["main"].method for e in ("a", "b")} == {"estimated"}


def test_aggregate_latency_is_the_inverse_variance_mean():
    mean, se = aggregate_latency([(0.10, 0.001), (0.11, 0.002)])
    w = np.array([1e6, 0.25e6])
    assert mean == pytest.approx((w * [0.10, 0.11]).sum() / w.sum())
    chi2 = (w * (np.array([0.10, 0.11]) - mean) ** 2).sum()  # one degree of freedom
    assert se == pytest.approx(np.sqrt(1 / w.sum()) * np.sqrt(chi2))
    assert aggregate_latency([(0.1, 0.003)]) == (0.1, 0.003)
