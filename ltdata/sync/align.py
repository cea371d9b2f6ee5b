"""Pseudo-synchronous steps: the tick grid, frame choice, interpolation, actions and runs.

The exact rules are in docs/sync.md. In short: ticks every control period over the range every
stream covers, anchored at ``ceil(start / period) * period`` (with ``tick_phase = "robust"``, shifted
by under a frame period to sit farthest from where the frame choice flips: ``robust_shift``); each
tick takes the latest frame captured at or before it (or the nearest); measured state is interpolated
linearly, the commanded target is held (zero-order); action k = target(t[k+1]) - target(t[k]); a tick
whose frame is too far or whose robot rows are too far apart ends a run, and nothing is interpolated
across it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..schema import Reason


@dataclass
class CameraTiming:
    name: str
    capture_ns: np.ndarray  # sorted capture time of every source frame


@dataclass
class StreamTiming:
    robot_ns: np.ndarray  # sorted robot-log times
    effector: np.ndarray  # (n, 2)
    target: np.ndarray  # (n, 2)
    extra: dict[str, np.ndarray]
    cameras: list[CameraTiming]


@dataclass
class Dropped:
    tick: int
    time_ns: int
    reason: Reason
    detail: str


@dataclass
class Aligned:
    """Valid steps (concatenated runs) plus what was dropped and why."""

    tick: np.ndarray  # int64 tick index on the episode grid
    time_ns: np.ndarray  # int64 tick time
    run: np.ndarray  # int32
    step: np.ndarray  # int32 step within its run
    effector: np.ndarray  # (n, 2)
    target: np.ndarray  # (n, 2)
    action: np.ndarray  # (n, 2)
    extra: dict[str, np.ndarray]
    frame_index: dict[str, np.ndarray]  # per camera
    capture_ns: dict[str, np.ndarray]
    offset_ns: dict[str, np.ndarray]  # tick - capture
    grid_ticks: int
    dropped: list[Dropped] = field(default_factory=list)
    tick_shift_ns: int = 0  # the grid's shift from multiples of the control period

    @property
    def n_steps(self) -> int:
        return int(self.tick.size)

    @property
    def n_runs(self) -> int:
        return int(self.run.max()) + 1 if self.run.size else 0


def tick_grid(start_ns: int, end_ns: int, period_ns: int) -> np.ndarray:
    """Ticks t0 + k * period <= end, with t0 = ceil(start / period) * period."""
    t0 = -((-start_ns) // period_ns) * period_ns
    if t0 > end_ns:
        return np.zeros(0, np.int64)
    n = (end_ns - t0) // period_ns + 1
    return t0 + np.arange(n, dtype=np.int64) * period_ns


def robust_shift(cameras: list[CameraTiming], start_ns: int, end_ns: int, period_ns: int, frame_choice: str,
                 step_ns: int = 500_000) -> int:
    """The grid shift (0 <= shift < the longest frame period) whose ticks sit farthest from where the frame
    choice flips: the captures for "latest", the midpoints between them for "nearest" (scored by the 10th
    percentile of each tick's distance to the nearest such boundary, for the worst camera).

    A tick half a period from every boundary keeps its frame under any latency error or capture jitter
    below half a frame period; a tick near one flips frame on a fraction of a millisecond of either."""
    bounds = [_boundaries(c.capture_ns, frame_choice) for c in cameras if c.capture_ns.size > 2]
    if not bounds:
        return 0
    longest = max(int(np.median(np.diff(b))) for b in bounds)
    shifts = np.arange(0, min(longest, period_ns), step_ns, dtype=np.int64)
    base = tick_grid(start_ns, end_ns - int(shifts[-1]), period_ns) if shifts.size else shifts
    if base.size == 0:  # no candidate, or no tick that every candidate keeps in range
        return 0
    ticks = base[None, :] + shifts[:, None]  # (candidates, ticks)
    tenth = ticks.shape[1] // 10
    margin = np.min([np.partition(_distance(b, ticks), tenth, axis=1)[:, tenth] for b in bounds], axis=0)
    return int(shifts[int(np.argmax(margin))])


def _boundaries(capture_ns: np.ndarray, frame_choice: str) -> np.ndarray:
    return capture_ns if frame_choice == "latest" else capture_ns[:-1] + np.diff(capture_ns) // 2


def _distance(bounds: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    nxt = np.clip(np.searchsorted(bounds, ticks), 1, bounds.size - 1)
    return np.minimum(np.abs(ticks - bounds[nxt - 1]), np.abs(bounds[nxt] - ticks))


def choose_frames(capture_ns: np.ndarray, ticks: np.ndarray, rule: str) -> np.ndarray:
    """Index of the frame for each tick (-1: none): latest at or before the tick, or nearest."""
    idx = np.searchsorted(capture_ns, ticks, side="right") - 1
    if rule == "nearest":
        nxt = np.minimum(idx + 1, capture_ns.size - 1)
        prev_d = np.where(idx >= 0, ticks - capture_ns[np.maximum(idx, 0)], np.iinfo(np.int64).max)
        next_d = np.abs(capture_ns[nxt] - ticks)
        idx = np.where(next_d < prev_d, nxt, idx)
    return idx


def _bracket(t: np.ndarray, ticks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    j = np.clip(np.searchsorted(t, ticks, side="right") - 1, 0, t.size - 2)
    w = (ticks - t[j]).astype(np.float64) / (t[j + 1] - t[j]).astype(np.float64)
    return j, w


def interpolate(t: np.ndarray, values: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    j, w = _bracket(t, ticks)
    w = w.reshape(-1, *([1] * (values.ndim - 1)))
    return values[j] + w * (values[j + 1] - values[j])


def hold(t: np.ndarray, values: np.ndarray, ticks: np.ndarray) -> np.ndarray:
    """Zero-order hold: the last value logged at or before each tick."""
    j = np.clip(np.searchsorted(t, ticks, side="right") - 1, 0, t.size - 1)
    return values[j]


def _runs(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Run id of each valid step (runs = maximal stretches of consecutive ticks) and run starts."""
    breaks = np.flatnonzero(np.diff(valid) > 1) + 1
    run_of = np.zeros(valid.size, np.int64)
    run_of[breaks] = 1
    return np.cumsum(run_of), breaks


@dataclass
class _Picks:
    """Per tick and camera: the frame chosen, its capture time and the offset tick - capture."""

    frames: dict[str, np.ndarray]
    captures: dict[str, np.ndarray]
    offsets: dict[str, np.ndarray]
    ok: np.ndarray  # every camera has a frame within the tolerance


def _shared_ticks(streams: StreamTiming, period_ns: int, frame_tolerance_ns: int, tick_phase: str,
                  frame_choice: str) -> tuple[np.ndarray, int]:
    """The grid over the time every stream covers (a camera counts until its last capture + tolerance),
    and its shift (none for "grid"; `robust_shift` for "robust")."""
    t_r = streams.robot_ns
    start = max([int(t_r[0])] + [int(c.capture_ns[0]) for c in streams.cameras])
    end = min([int(t_r[-1])] + [int(c.capture_ns[-1]) + frame_tolerance_ns for c in streams.cameras])
    shift = robust_shift(streams.cameras, start, end, period_ns, frame_choice) if tick_phase == "robust" else 0
    return tick_grid(start - shift, end - shift, period_ns) + shift, shift


def _pick_frames(cameras: list[CameraTiming], ticks: np.ndarray, rule: str, tolerance_ns: int) -> _Picks:
    """Each camera's frame for every tick by `rule`; a tick is ok when every camera has one within the tolerance."""
    frames, captures, offsets = {}, {}, {}
    ok = np.ones(ticks.size, bool)
    for cam in cameras:
        idx = choose_frames(cam.capture_ns, ticks, rule)
        have = idx >= 0
        cap = np.where(have, cam.capture_ns[np.maximum(idx, 0)], 0)
        off = ticks - cap
        ok &= have & (np.abs(off) <= tolerance_ns)
        frames[cam.name], captures[cam.name], offsets[cam.name] = idx, cap, off
    return _Picks(frames, captures, offsets, ok)


def _why_dropped(k: int, picks: _Picks, robot_ok: np.ndarray, t_r: np.ndarray, j: np.ndarray, ticks: np.ndarray,
                 tolerance_ns: int) -> Dropped:
    """Why step k is not a step: a camera without a frame near t[k], else a robot-log gap around t[k] or t[k+1]."""
    if not picks.ok[k]:
        bad = [c for c, f in picks.frames.items() if not (f[k] >= 0 and abs(picks.offsets[c][k]) <= tolerance_ns)]
        detail = ", ".join(
            f"{c}: no frame within {tolerance_ns / 1e6:.1f} ms"
            + (f" (nearest {picks.offsets[c][k] / 1e6:.1f} ms)" if picks.frames[c][k] >= 0 else "")
            for c in bad
        )
        return Dropped(k, int(ticks[k]), Reason.FRAME_GAP, detail)
    kk = k if not robot_ok[k] else k + 1
    gap = (t_r[j[kk] + 1] - t_r[j[kk]]) / 1e6
    at = (ticks[kk] - t_r[0]) / 1e9
    return Dropped(k, int(ticks[k]), Reason.ROBOT_GAP, f"robot log gap of {gap:.1f} ms around t={at:.3f} s")


def _keep_runs(valid: np.ndarray, ticks: np.ndarray, min_run_steps: int,
               dropped: list[Dropped]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(valid ticks, run of each, step within its run), runs shorter than `min_run_steps` moved to `dropped`."""
    run_of, breaks = _runs(valid)
    if min_run_steps > 1 and valid.size:
        short = np.bincount(run_of)[run_of] < min_run_steps
        for k in valid[short]:
            dropped.append(Dropped(int(k), int(ticks[k]), Reason.TOO_SHORT, f"run shorter than {min_run_steps} steps"))
        valid = valid[~short]
        run_of, breaks = _runs(valid)
    starts = np.concatenate([[0], breaks]) if valid.size else np.zeros(0, np.int64)
    step_in_run = np.arange(valid.size) - np.repeat(starts, np.diff(np.concatenate([starts, [valid.size]])))
    return valid, run_of, step_in_run


def _empty(streams: StreamTiming, n_ticks: int) -> Aligned:
    """No step: fewer than two ticks in the time every stream covers."""
    none = np.zeros(0, np.int64)
    cams = {c.name: none for c in streams.cameras}
    return Aligned(none, none, none.astype(np.int32), none.astype(np.int32), np.zeros((0, 2)), np.zeros((0, 2)),
                   np.zeros((0, 2)), {k: np.zeros(0) for k in streams.extra}, dict(cams), dict(cams), dict(cams),
                   int(n_ticks))


def align(
    streams: StreamTiming,
    period_ns: int,
    *,
    frame_choice: str = "latest",
    frame_tolerance_ns: int,
    robot_gap_ns: int,
    min_run_steps: int = 1,
    tick_phase: str = "grid",
) -> Aligned:
    """The steps of one episode: grid, frames, robot-log gaps, runs, then state and actions of the valid ticks."""
    ticks, shift = _shared_ticks(streams, period_ns, frame_tolerance_ns, tick_phase, frame_choice)
    if ticks.size < 2:
        return _empty(streams, ticks.size)
    t_r = streams.robot_ns
    j, _ = _bracket(t_r, ticks)
    robot_ok = (t_r[j + 1] - t_r[j]) <= robot_gap_ns
    picks = _pick_frames(streams.cameras, ticks, frame_choice, frame_tolerance_ns)
    # Step k needs its frame(s) and robot state at t[k], and the commanded target at t[k+1].
    step_ok = picks.ok[:-1] & robot_ok[:-1] & robot_ok[1:]
    dropped = [_why_dropped(int(k), picks, robot_ok, t_r, j, ticks, frame_tolerance_ns)
               for k in np.flatnonzero(~step_ok)]
    valid, run_of, step_in_run = _keep_runs(np.flatnonzero(step_ok), ticks, min_run_steps, dropped)
    dropped.sort(key=lambda d: d.tick)

    t_valid = ticks[valid]
    target_now = hold(t_r, streams.target, t_valid)
    return Aligned(
        tick=valid.astype(np.int64),
        time_ns=t_valid,
        run=run_of.astype(np.int32),
        step=step_in_run.astype(np.int32),
        effector=interpolate(t_r, streams.effector, t_valid),
        target=target_now,
        action=hold(t_r, streams.target, ticks[valid + 1]) - target_now,
        extra={k: interpolate(t_r, v, t_valid) for k, v in streams.extra.items()},
        frame_index={k: v[valid] for k, v in picks.frames.items()},
        capture_ns={k: v[valid] for k, v in picks.captures.items()},
        offset_ns={k: v[valid] for k, v in picks.offsets.items()},
        grid_ticks=int(ticks.size),
        dropped=dropped,
        tick_shift_ns=shift,
    )
