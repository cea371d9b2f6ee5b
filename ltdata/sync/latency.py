"""Camera latency from the data: effector speed vs. image motion energy, cross-correlated.

Motion energy is the share of pixels of a small grey image whose frame-to-frame difference exceeds
a few grey levels (plain mean differences drown in compression noise). A difference is placed at
the midpoint of its two frames' (fitted) receive times and skipped when it spans a dropped frame.
A frame received at r shows the scene at r - latency, so energy(m) correlates best with
speed(m - latency). What is correlated is how both change (their smoothed time derivatives), not
their levels: how much image motion a given speed makes varies with where the arm is in view and
with blocks that slide on after a push, and level correlation lets the loudest stretches pull the
lag (up to ~20 ms off on simulated play), while starts and stops line up whatever the gain.
Confidence comes from the spread of the lag over separate blocks of the episode (its standard
error), since peak height or prominence does not predict the error.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import LatencyEstimationConfig
from ..sources.video import iter_grey


@dataclass
class MotionEnergy:
    time_ns: np.ndarray  # midpoint of the two frames' clock times
    energy: np.ndarray


@dataclass
class LatencyEstimate:
    latency_s: float
    spread_s: float  # robust spread of per-block lags (inf when too few informative blocks)
    stderr_s: float  # spread / sqrt(blocks used): the uncertainty of the whole-episode lag
    confident: bool
    blocks_used: int
    lags_s: np.ndarray  # the coarse correlation curve, for the QA picture
    corr: np.ndarray

    def summary(self) -> dict:
        return {
            "latency_s": self.latency_s,
            "spread_s": None if not np.isfinite(self.spread_s) else self.spread_s,
            "stderr_s": None if not np.isfinite(self.stderr_s) else self.stderr_s,
            "confident": self.confident,
            "blocks_used": self.blocks_used,
        }


def motion_energy(video: Path, pts: np.ndarray, clock_ns: np.ndarray, slots: np.ndarray, cfg: LatencyEstimationConfig) -> MotionEnergy:
    """Decode once at low resolution and compute the motion energy between consecutive frames."""
    thr = np.int16(cfg.diff_threshold)
    times, energy = [], []
    prev = None
    prev_i = -1
    for frame_pts, grey in iter_grey(video, cfg.width):
        i = int(np.searchsorted(pts, frame_pts))
        if i >= pts.size or pts[i] != frame_pts:
            continue
        cur = grey.astype(np.int16)
        if prev is not None and slots[i] - slots[prev_i] == 1:
            energy.append(np.count_nonzero(np.abs(cur - prev) > thr) / cur.size)
            times.append((int(clock_ns[prev_i]) + int(clock_ns[i])) // 2)
        prev, prev_i = cur, i
    return MotionEnergy(np.asarray(times, np.int64), np.asarray(energy, np.float64))


def box_width(t_ns: np.ndarray, seconds: float) -> int:
    """Samples of a centred box about `seconds` long: odd, since an even box shifts the signal by half a sample."""
    return max(1, int(round(seconds / (np.median(np.diff(t_ns)) / 1e9)))) | 1


def effector_speed(t_ns: np.ndarray, xy: np.ndarray, smooth_s: float) -> tuple[np.ndarray, np.ndarray]:
    dt = np.diff(t_ns).astype(np.float64) / 1e9
    speed = np.linalg.norm(np.diff(xy, axis=0), axis=1) / dt
    mid = t_ns[:-1] + np.diff(t_ns) // 2
    return mid, smooth(speed, box_width(t_ns, smooth_s))


def _corr_curve(m_t: np.ndarray, energy: np.ndarray, s_t: np.ndarray, speed: np.ndarray, lags_ns: np.ndarray) -> np.ndarray:
    shifted = np.interp((m_t[None, :] - lags_ns[:, None]).ravel(), s_t, speed).reshape(lags_ns.size, m_t.size)
    a = shifted - shifted.mean(axis=1, keepdims=True)
    b = energy - energy.mean()
    denom = np.sqrt((a * a).sum(axis=1) * (b * b).sum())
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(denom > 0, (a @ b) / denom, 0.0)


def _best_lag(m_t, energy, s_t, speed, lo_ns: int, hi_ns: int) -> tuple[float, np.ndarray, np.ndarray]:
    """Coarse-to-fine search for the lag of maximum correlation (ns, with sub-step refinement)."""
    coarse = np.arange(lo_ns, hi_ns + 1, 5_000_000, dtype=np.int64)
    curve = _corr_curve(m_t, energy, s_t, speed, coarse)
    best = int(coarse[int(np.argmax(curve))])
    fine = np.arange(max(lo_ns, best - 6_000_000), min(hi_ns, best + 6_000_000) + 1, 500_000, dtype=np.int64)
    fcurve = _corr_curve(m_t, energy, s_t, speed, fine)
    k = int(np.argmax(fcurve))
    lag = float(fine[k])
    if 0 < k < fine.size - 1:  # parabolic refinement
        y0, y1, y2 = fcurve[k - 1], fcurve[k], fcurve[k + 1]
        denom = y0 - 2 * y1 + y2
        if denom < 0:
            lag += 0.5 * (y0 - y2) / denom * 500_000
    return lag, coarse, curve


def smooth(x: np.ndarray, width: int) -> np.ndarray:
    """Centred box filter (`width` must be odd, or the result shifts by half a sample)."""
    return np.convolve(x, np.ones(width) / width, mode="same") if width > 1 and x.size > width else x


def _no_estimate() -> LatencyEstimate:
    empty = np.zeros(0)
    return LatencyEstimate(float("nan"), float("inf"), float("inf"), False, 0, empty, empty)


def rate_of_change(t_ns: np.ndarray, x: np.ndarray, smooth_s: float) -> np.ndarray:
    """d/dt of `x` after a centred box of about `smooth_s`."""
    return np.gradient(smooth(x, box_width(t_ns, smooth_s)), t_ns / 1e9)


def estimate_latency(
    motion: MotionEnergy,
    robot_t_ns: np.ndarray,
    effector: np.ndarray,
    frame_period_s: float,
    cfg: LatencyEstimationConfig,
) -> LatencyEstimate:
    s_t, speed = effector_speed(robot_t_ns, effector, frame_period_s)
    m_t = motion.time_ns
    if m_t.size < 20 or s_t.size < 20:
        return _no_estimate()
    speed = rate_of_change(s_t, speed, cfg.change_smooth_s)
    energy = rate_of_change(m_t, smooth(motion.energy, 3), cfg.change_smooth_s)
    lo, hi = int(cfg.min_s * 1e9), int(cfg.max_s * 1e9)
    inside = (m_t - hi >= s_t[0]) & (m_t - lo <= s_t[-1])
    m_t, energy = m_t[inside], energy[inside]
    if m_t.size < 20 or np.std(energy) == 0 or np.std(speed) == 0:
        return _no_estimate()
    lag, coarse, curve = _best_lag(m_t, energy, s_t, speed, lo, hi)

    # Confidence: lag per block; blocks where the arm barely moves say nothing and are skipped.
    block_lags = []
    speed_at = np.interp(m_t, s_t, speed)
    moving = np.std(speed) * 0.25
    for idx in np.array_split(np.arange(m_t.size), max(1, cfg.blocks)):
        if idx.size < 20 or np.std(speed_at[idx]) < moving or np.std(energy[idx]) == 0:
            continue
        b_lag, _, _ = _best_lag(m_t[idx], energy[idx], s_t, speed, lo, hi)
        block_lags.append(b_lag)
    if len(block_lags) >= 3:
        dev = np.abs(np.asarray(block_lags) - lag)
        spread = float(1.4826 * np.median(dev)) / 1e9
    else:
        spread = float("inf")
    stderr = spread / np.sqrt(max(len(block_lags), 1))
    confident = bool(stderr <= cfg.max_stderr_s)
    return LatencyEstimate(lag / 1e9, spread, stderr, confident, len(block_lags), coarse / 1e9, curve)
