"""Camera latency from the data: image motion energy against what the robot log says moved, lagged.

Image side: motion energy, the share of pixels of a small grey image whose frame-to-frame
difference exceeds a few grey levels (plain mean differences drown in compression noise), placed at
the midpoint of its two frames' fitted clock times and skipped when it spans a dropped frame. A
frame received at r shows the scene at r - latency.

Robot side: the measured effector position (never its raw difference: 0.2 mm of sensor noise per
100 Hz row makes the differentiated speed mostly noise; the commanded target, noise-free, leads the
arm by its lag), resampled, smoothed as a position and only then differentiated. Six signals predict
how much of the picture changes: the speed, the speed times x and times y (how large the moving
parts appear where the arm is: a first-order gain map), the rate at which the segment from the robot
base to the effector sweeps area, |p x v| (the links; positions are in the robot base frame), and
|vx|, |vy| (links look different moving along and across). Each is averaged over one frame period,
as an energy sample spans one frame interval. The latency is the lag L for which energy(m) ~ c0 +
sum_i c_i signal_i(m - L) fits best (largest R^2, least squares), searched in 10 ms steps, then
1 ms, then refined parabolically. (Speed alone misses the picture's geometry: on independent-
recorder episodes its lag was 5 ms off in the median, 30 ms at worst; the six-signal fit explains
93-99 % of the energy of real-style, synthetic and simulated episodes.)

Confidence: a delete-one-block jackknife over `blocks` stretches of the episode gives the standard
error of the lag. Each replicate searches the whole lag range, so a peak that moves when one block
is left out (an ambiguous one) shows as a large error. All fits come from per-block sums computed in
one pass (a replicate's sums are the total minus its block's). A floor (`stderr_floor_s`, in
quadrature) covers what every block shares. Confident: standard error at most `max_stderr_s`, the
fit explains at least `min_r2` of the energy, and at least 3 blocks where something moves.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import LatencyEstimationConfig
from ..sources.video import iter_grey

_GRID_NS = 1_000_000  # robot signals are resampled every 1 ms (lags are whole steps of it)
_COARSE_NS, _FINE_NS, _FINE_SPAN_NS = 10_000_000, 1_000_000, 12_000_000
_MIN_SAMPLES = 40
_CHUNK = 128  # frames of motion energy computed at once
_STILL_M_S = 1e-6  # an effector never faster than this (m/s) does not move
_LOUD = 0.25  # a block whose energy varies less than this share of the mean block variance hardly moves


@dataclass
class MotionEnergy:
    time_ns: np.ndarray  # midpoint of the two frames' clock times
    energy: np.ndarray


@dataclass
class LatencyEstimate:
    latency_s: float
    stderr_s: float  # inf when it cannot be stated
    confident: bool
    blocks_used: int  # informative blocks (where something moves)
    r2: float  # how much of the motion energy the lagged robot signals explain
    why: str  # what made it (not) confident, in words
    lags_s: np.ndarray  # the coarse fit curve, for the QA picture
    fit: np.ndarray

    def summary(self) -> dict:
        finite = np.isfinite(self.latency_s)
        return {
            "latency_s": float(self.latency_s) if finite else None,
            "stderr_s": float(self.stderr_s) if np.isfinite(self.stderr_s) else None,
            "confident": self.confident,
            "blocks_used": self.blocks_used,
            "r2": round(float(self.r2), 4) if np.isfinite(self.r2) else None,
            "why": self.why,
        }


def motion_energy(video: Path, pts: np.ndarray, clock_ns: np.ndarray, slots: np.ndarray,
                  cfg: LatencyEstimationConfig) -> MotionEnergy:
    """Decode once at low resolution and compute the motion energy between consecutive frames, a
    chunk of frames at a time into one preallocated buffer (per-frame numpy calls and copies cost as
    much as a sixth of the decode)."""
    times, energy = [], []
    buf: np.ndarray | None = None
    index = np.zeros(_CHUNK + 1, np.int64)
    n = 0  # frames in the buffer

    def flush() -> None:
        later, earlier = buf[1:n], buf[:n - 1]
        diff = np.maximum(later, earlier)
        diff -= np.minimum(later, earlier)  # |later - earlier| in uint8: no widening, no overflow
        changed = np.count_nonzero(diff > cfg.diff_threshold, axis=(1, 2)) / buf[0].size
        i = index[:n]
        ok = np.diff(slots[i]) == 1  # a difference spanning a dropped frame says nothing
        times.append(((clock_ns[i[:-1]] + clock_ns[i[1:]]) // 2)[ok])
        energy.append(changed[ok])

    j = -1
    for frame_pts, image in iter_grey(video, cfg.width):
        j += 1  # frames come in presentation order: usually the next PTS
        if j >= pts.size or pts[j] != frame_pts:
            j = int(np.searchsorted(pts, frame_pts))
            if j >= pts.size or pts[j] != frame_pts:
                continue
        if buf is None:
            buf = np.empty((_CHUNK + 1, *image.shape), np.uint8)
        buf[n] = image
        index[n] = j
        n += 1
        if n == _CHUNK + 1:
            flush()
            buf[0], index[0], n = buf[n - 1], index[n - 1], 1  # the last frame starts the next chunk
    if n > 1:
        flush()
    if not times:
        return MotionEnergy(np.zeros(0, np.int64), np.zeros(0))
    return MotionEnergy(np.concatenate(times).astype(np.int64), np.concatenate(energy).astype(np.float64))


def smooth(x: np.ndarray, width: int) -> np.ndarray:
    """Centred box of `width` samples (made odd: an even box shifts by half a sample), edges held."""
    width = max(1, int(width)) | 1
    if width == 1 or x.size <= width:
        return x
    half = width // 2
    padded = np.concatenate([np.full(half + 1, x[0]), x, np.full(half, x[-1])])
    c = np.cumsum(padded)  # a running sum: linear in the length, whatever the width
    return (c[width:] - c[:-width]) / width


def robot_signals(t_ns: np.ndarray, effector: np.ndarray, frame_period_s: float,
                  cfg: LatencyEstimationConfig) -> tuple[np.ndarray, np.ndarray]:
    """(grid times, (6, n) signals) from measured effector positions on a 1 ms grid: speed, speed
    times x and y (from the episode's mean), sweep rate |p x v|, |vx| and |vy|; each averaged over a frame."""
    grid = np.arange(int(t_ns[0]), int(t_ns[-1]), _GRID_NS, dtype=np.int64)
    per_s = 1e9 / _GRID_NS
    box = round(cfg.position_smooth_s * per_s)
    pos = np.stack([smooth(np.interp(grid, t_ns, effector[:, k]), box) for k in range(2)], 1)
    vel = np.gradient(pos, axis=0) * per_s
    speed = np.hypot(vel[:, 0], vel[:, 1])
    centred = pos - pos.mean(axis=0)
    sweep = np.abs(pos[:, 0] * vel[:, 1] - pos[:, 1] * vel[:, 0])
    signals = [speed, speed * centred[:, 0], speed * centred[:, 1], sweep, np.abs(vel[:, 0]), np.abs(vel[:, 1])]
    frame = round(frame_period_s * per_s)
    return grid, np.stack([smooth(x, frame) for x in signals])


def _lagged(grid: np.ndarray, signals: np.ndarray, m_t: np.ndarray, lags_ns: np.ndarray) -> np.ndarray:
    """(k, lags, m): the robot signals at m_t - lag, from the nearest 1 ms grid sample. Lags are whole
    grid steps, so each sample keeps one rounding offset (at most 0.5 ms, uniform) for every lag:
    the fit curve stays smooth in the lag and unbiased."""
    base = np.rint((m_t - grid[0]) / _GRID_NS).astype(np.int64)
    return signals[:, np.clip(base[None, :] - (lags_ns // _GRID_NS)[:, None], 0, grid.size - 1)]


@dataclass
class _Sums:
    """Per lag and block what a least-squares fit of energy on [1, signals] needs. Any set of blocks
    is fitted from its summed sums: the whole episode, or all blocks but one (the jackknife), from
    one pass over the data."""

    gram: np.ndarray  # (lags, blocks, k + 1, k + 1): sums of x_i x_j, x_0 = 1
    cross: np.ndarray  # (lags, blocks, k + 1): sums of x_i e
    ee: np.ndarray  # (blocks,): sums of e^2

    @classmethod
    def of(cls, m_t: np.ndarray, energy: np.ndarray, grid: np.ndarray, signals: np.ndarray, lags_ns: np.ndarray,
           starts: np.ndarray) -> _Sums:
        x = _lagged(grid, signals, m_t, lags_ns)
        x = np.ascontiguousarray(np.concatenate([np.ones((1,) + x.shape[1:]), x]).transpose(1, 0, 2))  # (lags, k+1, m)
        ends = np.append(starts[1:], m_t.size)
        gram = np.stack([x[..., a:b] @ x[..., a:b].transpose(0, 2, 1) for a, b in zip(starts, ends)], axis=1)
        cross = np.stack([x[..., a:b] @ energy[a:b] for a, b in zip(starts, ends)], axis=1)
        return cls(gram, cross, np.add.reduceat(energy * energy, starts))

    def r2(self, leave_out: int | None = None) -> np.ndarray:
        """R^2 per lag over all blocks, or over all but block `leave_out`."""
        gram, cross, ee = self.gram.sum(axis=1), self.cross.sum(axis=1), self.ee.sum()
        if leave_out is not None:
            gram, cross, ee = gram - self.gram[:, leave_out], cross - self.cross[:, leave_out], ee - self.ee[leave_out]
        ridge = 1e-9 * np.trace(gram, axis1=1, axis2=2)[:, None, None] * np.eye(gram.shape[-1])
        coef = np.linalg.solve(gram + ridge, cross[..., None])[..., 0]
        n, mean_part = gram[:, 0, 0], cross[:, 0] ** 2 / np.maximum(gram[:, 0, 0], 1)
        total = ee - mean_part
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where((total > 0) & (n > 0), (np.einsum("li,li->l", coef, cross) - mean_part) / total, 0.0)


def _peak(lags_ns: np.ndarray, curve: np.ndarray) -> float:
    """The lag of the curve's maximum, refined parabolically between its neighbours."""
    k = int(np.argmax(curve))
    lag = float(lags_ns[k])
    if 0 < k < lags_ns.size - 1:
        y0, y1, y2 = curve[k - 1], curve[k], curve[k + 1]
        if y0 - 2 * y1 + y2 < 0:
            lag += 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2) * float(lags_ns[k + 1] - lags_ns[k])
    return lag


def _lags(coarse: np.ndarray, coarse_r2: np.ndarray, fine: np.ndarray, fine_r2: np.ndarray) -> np.ndarray:
    """Best lag of each fit: refined on the fine grid when its coarse peak lies inside it, else the coarse peak."""
    best = coarse[np.argmax(coarse_r2, axis=-1)]
    inside = (best >= fine[0]) & (best <= fine[-1])
    return np.where(inside, [_peak(fine, row) for row in fine_r2], [_peak(coarse, row) for row in coarse_r2])


def _no_estimate(why: str) -> LatencyEstimate:
    empty = np.zeros(0)
    return LatencyEstimate(float("nan"), float("inf"), False, 0, float("nan"), why, empty, empty)


def estimate_latency(
    motion: MotionEnergy,
    robot_t_ns: np.ndarray,
    effector: np.ndarray,
    frame_period_s: float,
    cfg: LatencyEstimationConfig,
) -> LatencyEstimate:
    lo, hi = int(cfg.min_s * 1e9), int(cfg.max_s * 1e9)
    if robot_t_ns.size < 2:
        return _no_estimate("robot log too short")
    grid, signals = robot_signals(robot_t_ns, effector, frame_period_s, cfg)
    m_t = motion.time_ns
    energy = smooth(motion.energy, 3)
    inside = (m_t - hi >= grid[0]) & (m_t - lo <= grid[-1])  # the lagged robot signals must exist
    m_t, energy = m_t[inside], energy[inside]
    if m_t.size < _MIN_SAMPLES or grid.size < _MIN_SAMPLES:
        return _no_estimate(f"only {m_t.size} frame pairs overlap the robot log")
    if np.std(energy) == 0 or signals[0].max() < _STILL_M_S:
        return _no_estimate("nothing moves (in the picture or in the robot log)")
    starts = np.array([ix[0] for ix in np.array_split(np.arange(m_t.size), cfg.blocks)])
    coarse = np.arange(lo, hi + 1, _COARSE_NS, dtype=np.int64)
    csums = _Sums.of(m_t, energy, grid, signals, coarse, starts)
    coarse_curve = csums.r2()
    best = int(coarse[int(np.argmax(coarse_curve))])
    fine = np.arange(max(lo, best - _FINE_SPAN_NS), min(hi, best + _FINE_SPAN_NS) + 1, _FINE_NS, dtype=np.int64)
    fsums = _Sums.of(m_t, energy, grid, signals, fine, starts)
    fine_curve = fsums.r2()
    lag, r2 = _peak(fine, fine_curve), float(fine_curve.max())

    # Delete-one-block jackknife, each replicate searched over the whole range (a peak that moves
    # when one block is left out is an ambiguous one, and its spread says so).
    k = starts.size
    jack = _lags(coarse, np.stack([csums.r2(b) for b in range(k)]), fine, np.stack([fsums.r2(b) for b in range(k)]))
    se_jack = float(np.sqrt((k - 1) / k * np.sum((jack - jack.mean()) ** 2))) / 1e9
    stderr = float(np.hypot(se_jack, cfg.stderr_floor_s))
    counts = np.diff(np.append(starts, m_t.size))
    block_mean = np.add.reduceat(energy, starts) / counts
    energy_var = csums.ee / counts - block_mean ** 2  # the energy does not depend on the lag
    informative = int(np.count_nonzero(energy_var >= _LOUD * energy_var.mean()))
    if informative < 3:
        why, confident = f"{informative} informative blocks (need 3)", False
    elif r2 < cfg.min_r2:
        why, confident = f"the lagged robot motion explains only {r2:.0%} of the image motion", False
    elif stderr > cfg.max_stderr_s:
        why, confident = f"standard error {stderr * 1e3:.1f} ms is over {cfg.max_stderr_s * 1e3:.1f} ms", False
    else:
        why, confident = f"standard error {stderr * 1e3:.1f} ms over {k} blocks, R^2 {r2:.2f}", True
    return LatencyEstimate(lag / 1e9, stderr, confident, informative, r2, why, coarse / 1e9, coarse_curve)
