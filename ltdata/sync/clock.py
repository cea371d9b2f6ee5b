"""Camera frame clocks: a robust linear fit of receive time against camera frame number.

Host receive times jitter by milliseconds; at 30 Hz -> 5 Hz a tick can sit a few ms from a capture
for a whole episode, so raw receive times would flip frame choices. Frames are therefore placed on
a fitted clock ``receive = a + b * slot``, where ``slot`` counts camera frame periods (dropped
frames leave holes in the slot numbers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SLIP_SHARE = 0.35  # of a period: a frame this far off the fitted clock is suspect
_REFITS = 6
_WINDOW = 12  # frames on each side of a collision renumbered together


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
    slip_at: int = 0  # first frame of the longest run of frames far off the fit on one side
    slip_run: int = 0  # its length (0: none); a long run means a stretch numbered a slot off

    def summary(self) -> dict:
        return {
            "period_ns": self.period_ns,
            "fps": 1e9 / self.period_ns,
            "residual_std_ms": self.residual_std_ns / 1e6,
            "residual_max_ms": self.residual_max_ns / 1e6,
            "outliers": self.outliers,
            "dropped_frames": self.dropped,
            "source": self.source,
            "slip_run": self.slip_run,
        }


def _slots_from_gaps(t: np.ndarray, period: float) -> np.ndarray:
    """Slots from the gaps between jitter-free (hardware) times."""
    steps = np.maximum(1, np.rint(np.diff(t) / period)).astype(np.int64)
    return np.concatenate([[0], np.cumsum(steps)])


def _coherence(y: np.ndarray, f0: float, df: float, n: int) -> np.ndarray:
    """|mean of exp(2 pi i y f)| for the frequencies f0 + j df, j < n: 1 when every frame sits on one
    phase. The phasors of the next frequency are the last ones times a fixed step (no exp per point)."""
    z = np.exp(2j * np.pi * y * f0)
    step = np.exp(2j * np.pi * y * df)
    out = np.empty(n)
    for j in range(n):
        out[j] = abs(z.sum()) / y.size
        z *= step
    return out


def _period(y: np.ndarray, nominal: float) -> float:
    """The frame period: the one that puts every frame on a common phase (a periodogram of the receive
    times), searched on ever longer prefixes of the episode, each within a peak width of the last.
    Gaps and drops cost nothing, jitter only lowers the peak. (Medians of frame-to-frame gaps are
    biased when late frames delay the next ones, and baselines that stopped at 64 frames left
    10-20 us of error in 30 s episodes: enough drift to number a run of frames one slot late.)"""
    diffs = np.diff(y)
    single = diffs[(diffs > 0.5 * nominal) & (diffs < 1.5 * nominal)]
    f = 1.0 / (float(np.median(single)) if single.size else nominal)
    lo, hi = 0.95 * f, 1.05 * f
    n = min(y.size, 128)
    while True:
        width = 1.0 / max(float(y[n - 1] - y[0]), 1.0 / f)  # the peak's half width in frequency
        df = width / 4
        coh = _coherence(y[:n], lo, df, int((hi - lo) / df) + 2)
        k = int(np.argmax(coh))
        f = lo + k * df
        if 0 < k < coh.size - 1:  # parabolic refinement
            c0, c1, c2 = coh[k - 1], coh[k], coh[k + 1]
            if c0 - 2 * c1 + c2 < 0:
                f += 0.5 * (c0 - c2) / (c0 - 2 * c1 + c2) * df
        if n == y.size:
            return 1.0 / f
        n = min(y.size, 4 * n)
        lo, hi = f - width, f + width


def _slot_on_line(y: np.ndarray, a: float, b: float) -> np.ndarray:
    """The nearest slot of every frame on the line ``a + b * slot``, collisions resolved, from 0."""
    slots = _resolve_collisions(y, np.rint((y - a) / b).astype(np.int64), a, b)
    return slots - slots[0]


def _slots_from_phase(y: np.ndarray, nominal: float) -> np.ndarray:
    """Slots for jittery receive times: the phase of every frame against the estimated period.

    Counting gaps accumulates errors (a 50 ms gap is one late frame or one drop); the phase of
    every frame against the right period does not, since jitter is far below half a period.
    """
    p0 = _period(y, nominal)
    phase = np.angle(np.exp(2j * np.pi * y / p0).mean()) / (2 * np.pi) * p0
    return _slot_on_line(y, phase, p0)


def _resolve_collisions(y: np.ndarray, slots: np.ndarray, a: float, b: float) -> np.ndarray:
    """Frames that share a slot: one of them jittered past half a period (and, since frames arrive in
    order, a late frame makes the next one look late too). Around each collision the frames get the
    strictly increasing slots, each within two of its nearest, with the least squared distance to
    the line: the most likely numbering for Gaussian jitter. Elsewhere the nearest slot already is."""
    slots = slots.copy()
    bad = np.flatnonzero(np.diff(slots) <= 0)
    if not bad.size:
        return slots
    # windows of frames around the collisions, merged where they touch
    lo, hi = np.maximum(bad - _WINDOW, 0), np.minimum(bad + 1 + _WINDOW, slots.size - 1)
    start = lo[0]
    for k in range(bad.size):
        if k + 1 < bad.size and lo[k + 1] <= hi[k] + 1:
            continue
        end = int(hi[k])
        left = int(slots[start - 1]) if start > 0 else None
        right = int(slots[end + 1]) if end + 1 < slots.size else None
        slots[start:end + 1] = _best_numbering(y[start:end + 1], slots[start:end + 1], a, b, left, right)
        if k + 1 < bad.size:
            start = lo[k + 1]
    order = np.arange(slots.size)
    return np.maximum.accumulate(slots - order) + order  # strictly increasing, whatever happened


def _best_numbering(y: np.ndarray, nearest: np.ndarray, a: float, b: float, left: int | None,
                    right: int | None) -> np.ndarray:
    """Dynamic programme over candidate slots nearest-2..nearest+2 (strictly increasing, above `left`
    and below `right`), minimizing the squared residuals; the nearest slots where nothing fits.

    Candidates are in slot order, so the predecessors a candidate allows form a prefix of the
    previous frame's candidates: one running minimum per frame. A window is a few dozen frames:
    plain Python beats numpy on 5-element steps."""
    ys, ns = y.tolist(), nearest.tolist()
    inf = float("inf")
    offsets = range(-2, 3)

    def cost(i: int, slot: int) -> float:
        if (i == 0 and left is not None and slot <= left) or (i == len(ys) - 1 and right is not None and slot >= right):
            return inf
        r = (ys[i] - a - b * slot) / b
        return r * r

    total = [cost(0, ns[0] + o) for o in offsets]
    back: list[list[int]] = []
    for i in range(1, len(ys)):
        prefix, at, best, best_at = [], [], inf, -1
        for j, value in enumerate(total):
            if value < best:
                best, best_at = value, j
            prefix.append(best)
            at.append(best_at)
        step = ns[i] - ns[i - 1]
        row, links = [], []
        for q, o in enumerate(offsets):
            k = min(4, step + q - 1)  # previous candidates j <= k have a smaller slot
            if k < 0 or at[k] < 0:
                row.append(inf)
                links.append(-1)
            else:
                row.append(prefix[k] + cost(i, ns[i] + o))
                links.append(at[k])
        total = row
        back.append(links)
    j = min(range(5), key=total.__getitem__)
    if total[j] == inf:
        return nearest
    pick = [j]
    for links in reversed(back):
        pick.append(links[pick[-1]])
    return nearest + np.asarray(pick[::-1], np.int64) - 2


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
        # Slots and line fitted in turn: the whole-episode line numbers the frames its period
        # estimate could not, until the numbering no longer changes.
        slots = _slots_from_phase(y, 1e9 / nominal_hz)
        for _ in range(_REFITS):
            a, b, keep = _robust_line(slots.astype(np.float64), y)
            again = _slot_on_line(y, a, b)
            if np.array_equal(again, slots):
                break
            slots = again
        fitted = a + b * slots
        source = "receive"
        period_ns = b
    res = y - fitted
    slip_at, slip_run = _longest_slip(res, period_ns) if source == "receive" else (0, 0)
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
        slip_at=slip_at,
        slip_run=slip_run,
    )


def _longest_slip(res: np.ndarray, period: float) -> tuple[int, int]:
    """(first frame, length) of the longest run of consecutive frames that sit more than
    `SLIP_SHARE` of a period off the fitted clock on the same side. Numbered one slot off, frames sit
    about half a period off; jitter alone rarely puts several in a row there (5 ms Gaussian jitter at
    30 Hz: one 4-frame run in ~10^8 frames)."""
    side = np.where(res > SLIP_SHARE * period, 1, np.where(res < -SLIP_SHARE * period, -1, 0))
    change = np.flatnonzero(np.diff(side) != 0) + 1
    starts = np.concatenate([[0], change])
    lengths = np.diff(np.concatenate([starts, [side.size]]))
    lengths[side[starts] == 0] = 0
    k = int(np.argmax(lengths))
    return int(starts[k]), int(lengths[k])
