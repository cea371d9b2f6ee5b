"""`sync.tick_phase = "robust"`: the 5 Hz grid shifted so that ticks sit midway between captures, where a
latency error or capture jitter cannot change a tick's frame (docs/sync.md, rule 3)."""

from __future__ import annotations

import numpy as np
import pytest

from ltdata.config import load_pipeline
from ltdata.sync.align import CameraTiming, StreamTiming, align, choose_frames, robust_shift
from tests.support.frame_truth import frame_ok

PERIOD = 200_000_000  # 5 Hz
FRAME = 33_333_333  # 30 Hz


def _captures(phase_ns: int, seconds: float = 60.0, jitter_ns: float = 0.0, seed: int = 0) -> np.ndarray:
    """30 Hz captures whose schedule sits `phase_ns` after the 200 ms grid, with Gaussian capture jitter."""
    n = int(seconds * 30)
    sched = 10 * PERIOD + phase_ns + np.arange(n, dtype=np.int64) * FRAME
    return sched + np.rint(np.random.default_rng(seed).normal(0, jitter_ns, n)).astype(np.int64)


def _streams(capture_ns: np.ndarray) -> StreamTiming:
    t_r = np.arange(capture_ns[0] - 10**9, capture_ns[-1] + 10**9, 10_000_000, dtype=np.int64)  # 100 Hz
    xy = np.zeros((t_r.size, 2))
    return StreamTiming(t_r, xy, xy, {}, [CameraTiming("cam", capture_ns)])


def _distance_to_captures(capture_ns: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    return np.min(np.abs(ticks[:, None] - capture_ns[None, :]), axis=1)


@pytest.mark.parametrize("phase_ms", [-1.0, 0.05, 0.8, 9.0, 30.0])
def test_robust_ticks_sit_midway_between_captures(phase_ms):
    cap = _captures(int(phase_ms * 1e6))
    start, end = int(cap[0]), int(cap[-1])
    shift = robust_shift([CameraTiming("cam", cap)], start, end, PERIOD, "latest")
    assert 0 <= shift < FRAME
    aligned = align(_streams(cap), PERIOD, frame_tolerance_ns=2 * FRAME, robot_gap_ns=50_000_000, tick_phase="robust")
    assert aligned.tick_shift_ns == shift
    assert np.all((aligned.time_ns - shift) % PERIOD == 0)  # still a 5 Hz grid, only shifted
    d = _distance_to_captures(cap, aligned.time_ns)
    assert d.min() >= FRAME / 2 - 600_000  # within the 0.5 ms search step of midway


def test_nearest_ticks_sit_on_captures():
    cap = _captures(int(16e6))
    shift = robust_shift([CameraTiming("cam", cap)], int(cap[0]), int(cap[-1]), PERIOD, "nearest")
    ticks = 11 * PERIOD + shift + np.arange(100, dtype=np.int64) * PERIOD
    assert _distance_to_captures(cap, ticks).max() <= 600_000  # farthest from the midpoints is at a capture


def test_too_few_frames_or_ticks_leave_the_grid_unshifted():
    one = [CameraTiming("cam", np.array([0, FRAME], np.int64))]
    assert robust_shift(one, 0, 10 * PERIOD, PERIOD, "latest") == 0  # no frame period to place ticks in
    stacked = [CameraTiming("cam", np.zeros(5, np.int64))]  # every frame at one time: a period of 0
    assert robust_shift(stacked, 0, 10 * PERIOD, PERIOD, "latest") == 0
    cap = _captures(0, seconds=0.1)
    assert robust_shift([CameraTiming("cam", cap)], int(cap[0]), int(cap[0]) + 1000, PERIOD, "latest") == 0


def test_grid_is_unshifted_by_default():
    cap = _captures(int(0.8e6))
    aligned = align(_streams(cap), PERIOD, frame_tolerance_ns=2 * FRAME, robot_gap_ns=50_000_000)
    assert aligned.tick_shift_ns == 0 and np.all(aligned.time_ns % PERIOD == 0)


def test_robust_phase_keeps_frames_under_latency_error_and_capture_jitter():
    """Ticks 0.8 ms after the captures: with a 1.6 ms latency error and 1 ms capture jitter the unshifted
    grid picks frames one off (not excused: the true capture is > 2 ms from the tick); the robust one never."""
    true_cap = _captures(int(0.8e6), jitter_ns=1e6, seed=3)
    sched = _captures(int(0.8e6))
    estimated = sched - 1_600_000  # what a frame clock and a latency 1.6 ms too large give
    for phase, want_all in (("grid", False), ("robust", True)):
        aligned = align(_streams(estimated), PERIOD, frame_tolerance_ns=2 * FRAME, robot_gap_ns=50_000_000,
                        tick_phase=phase)
        picked = choose_frames(estimated, aligned.time_ns, "latest")
        ok = frame_ok(true_cap, aligned.time_ns, picked)
        assert bool(ok.all()) is want_all, (phase, int((~ok).sum()))


def test_bundled_pipelines():
    assert load_pipeline("language_table_real").sync.tick_phase == "robust"
    assert load_pipeline("language_table_sim").sync.tick_phase == "grid"  # the simulator's own control ticks
