"""The frame clock numbers every frame right in short episodes too, and a stretch it cannot number is
a `clock_slip` reject, never silence."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ltdata.stages.ingest import ingest
from ltdata.sync.clock import fit_frame_clock
from tests.support.pipelines import small_pipeline


def _receive(seed: int, duration_s: float, drop_rate: float,
             jitter_s: float = 0.005) -> tuple[np.ndarray, np.ndarray, float]:
    """Receive times of a 30 Hz camera whose clock is a few ppm off: capture jitter 1 ms, receive jitter,
    drops, frames in order (a late frame holds up the next). Returns (receive ns, true slots, period s)."""
    rng = np.random.default_rng(seed)
    period = (1 + rng.uniform(-40, 40) * 1e-6) / 30
    n = int(duration_s / period)
    keep = rng.random(n) >= drop_rate
    keep[0] = keep[-1] = True
    slot = np.arange(n)[keep]
    t = 1.7e9 + slot * period + rng.normal(0, 0.001, slot.size) + 0.1 + rng.normal(0, jitter_s, slot.size)
    receive = np.rint(t * 1e9).astype(np.int64)
    for i in range(1, receive.size):
        receive[i] = max(receive[i], receive[i - 1] + 1)
    return receive, slot, period


def _slot_errors(fitted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Frames whose slot differs from the truth (up to one constant for the whole episode)."""
    d = fitted - truth
    return np.flatnonzero(d != np.bincount(d - d.min()).argmax() + d.min())


@pytest.mark.parametrize("seed,drop_rate", [(31, 0.0), (54, 0.0), (79, 0.0), (18, 0.02), (43, 0.02), (54, 0.02)])
def test_short_episodes_no_longer_slip(seed, drop_rate):
    """30 s episodes where a period estimated over at most 64 frames numbered runs of 15-335 frames a
    slot off (measured with the previous clock on these seeds)."""
    receive, slot, period = _receive(seed, 30.0, drop_rate)
    clock = fit_frame_clock(receive, 30.0)
    assert _slot_errors(clock.slots, slot).size == 0
    assert abs(clock.period_ns - period * 1e9) < 2_000  # within 2 us over 30 s
    assert clock.slip_run < 6


@pytest.mark.parametrize("duration_s", [30.0, 60.0])
@pytest.mark.parametrize("drop_rate", [0.0, 0.02])
def test_slots_over_many_episodes(duration_s, drop_rate):
    """25 episodes each: at most a lone frame whose receive jitter put it past half a period next to a
    free slot (an ambiguity no numbering can resolve), never a run."""
    wrong = []
    for seed in range(100, 125):
        receive, slot, _ = _receive(seed, duration_s, drop_rate)
        clock = fit_frame_clock(receive, 30.0)
        bad = _slot_errors(clock.slots, slot)
        assert bad.size <= 1 and clock.slip_run < 6, (seed, bad)
        wrong.append(bad.size)
    assert sum(wrong) <= 2


def test_fit_is_exact_without_jitter_and_numbers_drops():
    receive, slot, period = _receive(0, 12.0, 0.1, jitter_s=0.0)
    clock = fit_frame_clock(receive, 30.0)
    assert _slot_errors(clock.slots, slot).size == 0
    assert clock.dropped == slot[-1] - slot[0] + 1 - slot.size
    assert clock.residual_std_ns < 1.5e6 and clock.slip_run <= 1


def test_a_stretch_half_a_period_off_is_reported_as_a_slip():
    receive, slot, period = _receive(3, 30.0, 0.0, jitter_s=0.001)
    receive[300:330] += int(0.5 * period * 1e9)  # 30 frames that can be numbered either way
    clock = fit_frame_clock(receive, 30.0)
    assert clock.slip_run >= 25 and 295 <= clock.slip_at <= 305


def test_clock_slip_is_an_episode_reject(make_episode, tmp_path):
    good, _ = make_episode("good", duration_s=8.0, jitter_s=0.002)
    bad, _ = make_episode("bad", duration_s=8.0, jitter_s=0.002, seed=4)
    table = pq.read_table(bad / "main.frames.parquet")
    receive = table["receive_time"].to_numpy().copy()
    receive[60:80] += 16_000_000  # 20 frames half a period late: their frame numbers cannot be told
    pq.write_table(pa.table({"receive_time": pa.array(receive)}), bad / "main.frames.parquet")
    report = ingest(good.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    assert report.episodes == 1 and report.rejected_episodes == 1
    slip = [r for r in report.rejects if r.reason == "clock_slip"]
    assert len(slip) == 1 and slip[0].file.endswith("bad/main.frames.parquet") and slip[0].record.startswith("frames ")
    assert "camera.clock_slip_frames" in slip[0].message
