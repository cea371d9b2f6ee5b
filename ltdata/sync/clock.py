"""Camera frame clocks: a robust linear fit of receive time against camera frame number.

Host receive times jitter by milliseconds; at 30 Hz -> 5 Hz a tick can sit a few ms from a capture
for a whole episode, so raw receive times would flip frame choices. Frames are therefore placed on
a fitted clock ``receive = a + b * slot``, where ``slot`` counts camera frame periods (dropped
frames leave holes in the slot numbers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FrameClock:
    slots: np.ndarray  # int64 camera frame number of each received frame
    clock_ns: np.ndarray  # int64 fitted receive time of each frame
    period_ns: float  # fitted frame period
    residual_std_ns: float
    residual_max_ns: float
    outliers: int  # frames whose receive time was far off the fit (excluded from it)
    dropped: int  # frames missing between the first and the last slot
    source: str  # "receive" or "hardware"

    def summary(self) -> dict:
        return {
            "period_ns": self.period_ns,
            "fps": 1e9 / self.period_ns,
            "residual_std_ms": self.residual_std_ns / 1e6,
            "residual_max_ms": self.residual_max_ns / 1e6,
            "outliers": self.outliers,
            "dropped_frames": self.dropped,
            "source": self.source,
        }


def _slots_from_gaps(t: np.ndarray, period: float) -> np.ndarray:
    """Slots from the gaps between jitter-free (hardware) times."""
    steps = np.maximum(1, np.rint(np.diff(t) / period)).astype(np.int64)
    return np.concatenate([[0], np.cumsum(steps)])


def _period(y: np.ndarray, nominal: float) -> float:
    """The frame period from ever longer baselines: over k frames the number of periods is known
    from the previous estimate, and the jitter's share of the baseline shrinks as 1/k."""
    diffs = np.diff(y)
    single = diffs[(diffs > 0.5 * nominal) & (diffs < 1.5 * nominal)]
    p = float(np.median(single)) if single.size else nominal
    k = 8
    while k < y.size // 2:
        span = y[k:] - y[:-k]
        p = float(np.median(span / np.rint(span / p)))
        k *= 8
    return p


def _slots_from_phase(y: np.ndarray, nominal: float) -> np.ndarray:
    """Slots for jittery receive times: the phase of every frame against the fitted period.

    Counting gaps accumulates errors (a 50 ms gap is one late frame or one drop); the phase of
    every frame against the right period does not, since jitter is far below half a period.
    """
    p0 = _period(y, nominal)
    phase = np.angle(np.exp(2j * np.pi * y / p0).mean()) / (2 * np.pi) * p0
    slots = _resolve_collisions(y, np.rint((y - phase) / p0).astype(np.int64), phase, p0)
    return slots - slots[0]


def _resolve_collisions(y: np.ndarray, slots: np.ndarray, phase: float, period: float) -> np.ndarray:
    """Two frames on one slot: one of them jittered past half a period. Move the one that sits
    farther from the slot to its free neighbour slot (a late first frame back, an early second
    frame forward). Never cascade: later frames keep their own slots."""
    slots = slots.copy()
    for i in np.flatnonzero(np.diff(slots) <= 0) + 1:
        if slots[i] > slots[i - 1]:
            continue  # fixed by an earlier move
        res_prev = y[i - 1] - (phase + period * slots[i - 1])
        res_cur = y[i] - (phase + period * slots[i])
        prev_free = i < 2 or slots[i - 2] < slots[i - 1] - 1
        if abs(res_prev) > abs(res_cur) and prev_free:
            slots[i - 1] -= 1
        else:
            slots[i] = slots[i - 1] + 1
    order = np.arange(slots.size)
    return np.maximum.accumulate(slots - order) + order  # strictly increasing


def _robust_line(x: np.ndarray, y: np.ndarray, iterations: int = 4) -> tuple[float, float, np.ndarray]:
    keep = np.ones(x.size, bool)
    a = b = 0.0
    for _ in range(iterations):
        if keep.sum() < 2:
            break
        b, a = np.polyfit(x[keep], y[keep], 1)
        res = y - (a + b * x)
        mad = np.median(np.abs(res[keep] - np.median(res[keep]))) * 1.4826
        new_keep = np.abs(res) <= max(4.0 * mad, 1e5)  # never tighter than 0.1 ms
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return a, b, keep


def fit_frame_clock(receive_ns: np.ndarray, nominal_hz: float, hardware_ns: np.ndarray | None = None) -> FrameClock:
    """Fit the frame clock of one camera; `hardware_ns` (camera timestamps) win when given."""
    r0 = int(receive_ns[0])
    y = (receive_ns - r0).astype(np.float64)
    if receive_ns.size == 1:
        return FrameClock(np.zeros(1, np.int64), receive_ns.copy(), 1e9 / nominal_hz, 0.0, 0.0, 0, 0, "receive")
    if hardware_ns is not None:
        h = (hardware_ns - hardware_ns[0]).astype(np.float64)
        period = float(np.median(np.diff(h)))
        slots = _slots_from_gaps(h, period)
        a, b, keep = _robust_line(h, y)
        # Camera and host clocks differ by ppm: keep the slope only when the data can tell it from 1.
        res = (y - (a + b * h))[keep]
        se = np.std(res) / (np.std(h[keep]) * np.sqrt(max(keep.sum() - 2, 1)))
        if abs(b - 1.0) < 3 * se:
            b = 1.0
            a = float(np.median((y - h)[keep]))
        fitted = a + b * h
        source = "hardware"
        period_ns = b * period
    else:
        slots = _slots_from_phase(y, 1e9 / nominal_hz)
        a, b, keep = _robust_line(slots.astype(np.float64), y)
        # Re-slot on the fitted clock (robust to one late frame followed by an early one).
        refit = np.rint((y - a) / b).astype(np.int64)
        if np.all(np.diff(refit) > 0):
            slots = refit - refit[0]
            a, b, keep = _robust_line(slots.astype(np.float64), y)
        fitted = a + b * slots
        source = "receive"
        period_ns = b
    res = y - fitted
    clock = r0 + np.rint(fitted).astype(np.int64)
    return FrameClock(
        slots=slots.astype(np.int64),
        clock_ns=clock,
        period_ns=float(period_ns),
        residual_std_ns=float(np.std(res[keep])) if keep.any() else 0.0,
        residual_max_ns=float(np.max(np.abs(res))),
        outliers=int((~keep).sum()),
        dropped=int(slots[-1] + 1 - slots.size),
        source=source,
    )
