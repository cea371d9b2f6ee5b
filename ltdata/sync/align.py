"""Pseudo-synchronous steps: the tick grid, frame choice, interpolation, actions and runs.

The exact rules are in docs/sync.md. In short: ticks every control period over the range every
stream covers, anchored at ``ceil(start / period) * period``; each tick takes the latest frame
captured at or before it (or the nearest); measured state is interpolated linearly, the commanded
target is held (zero-order); action k = target(t[k+1]) - target(t[k]); a tick whose frame is too
far or whose robot rows are too far apart ends a run, and nothing is interpolated across it.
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


def align(
    streams: StreamTiming,
    period_ns: int,
    *,
    frame_choice: str = "latest",
    frame_tolerance_ns: int,
    robot_gap_ns: int,
    min_run_steps: int = 1,
) -> Aligned:
    t_r = streams.robot_ns
    start = max([int(t_r[0])] + [int(c.capture_ns[0]) for c in streams.cameras])
    end = min([int(t_r[-1])] + [int(c.capture_ns[-1]) + frame_tolerance_ns for c in streams.cameras])
    end = min(end, int(t_r[-1]))
    ticks = tick_grid(start, end, period_ns)
    n_ticks = ticks.size
    empty = np.zeros(0, np.int64)
    if n_ticks < 2:
        return Aligned(empty, empty, empty.astype(np.int32), empty.astype(np.int32), np.zeros((0, 2)), np.zeros((0, 2)),
                       np.zeros((0, 2)),
                       {k: np.zeros(0) for k in streams.extra}, {c.name: empty for c in streams.cameras},
                       {c.name: empty for c in streams.cameras}, {c.name: empty for c in streams.cameras}, int(n_ticks))

    j, _ = _bracket(t_r, ticks)
    robot_ok = (t_r[j + 1] - t_r[j]) <= robot_gap_ns
    frame_ok = np.ones(n_ticks, bool)
    frames, captures, offsets = {}, {}, {}
    for cam in streams.cameras:
        idx = choose_frames(cam.capture_ns, ticks, frame_choice)
        have = idx >= 0
        cap = np.where(have, cam.capture_ns[np.maximum(idx, 0)], 0)
        off = ticks - cap
        ok = have & (np.abs(off) <= frame_tolerance_ns)
        frame_ok &= ok
        frames[cam.name], captures[cam.name], offsets[cam.name] = idx, cap, off

    # Step k needs its frame(s) and robot state at t[k], and the commanded target at t[k+1].
    step_ok = frame_ok[:-1] & robot_ok[:-1] & robot_ok[1:]
    dropped: list[Dropped] = []
    for k in np.flatnonzero(~step_ok):
        if not frame_ok[k]:
            bad = [c.name for c in streams.cameras
                   if not (frames[c.name][k] >= 0 and abs(offsets[c.name][k]) <= frame_tolerance_ns)]
            detail = ", ".join(
                f"{c}: no frame within {frame_tolerance_ns / 1e6:.1f} ms"
                + (f" (nearest {offsets[c][k] / 1e6:.1f} ms)" if frames[c][k] >= 0 else "")
                for c in bad
            )
            dropped.append(Dropped(int(k), int(ticks[k]), Reason.FRAME_GAP, detail))
        else:
            kk = k if not robot_ok[k] else k + 1
            gap = (t_r[j[kk] + 1] - t_r[j[kk]]) / 1e6
            at = (ticks[kk] - t_r[0]) / 1e9
            detail = f"robot log gap of {gap:.1f} ms around t={at:.3f} s"
            dropped.append(Dropped(int(k), int(ticks[k]), Reason.ROBOT_GAP, detail))

    valid = np.flatnonzero(step_ok)
    run_of, breaks = _runs(valid)
    if min_run_steps > 1 and valid.size:
        short = np.bincount(run_of)[run_of] < min_run_steps
        for k in valid[short]:
            dropped.append(Dropped(int(k), int(ticks[k]), Reason.TOO_SHORT, f"run shorter than {min_run_steps} steps"))
        valid = valid[~short]
        run_of, breaks = _runs(valid)
    dropped.sort(key=lambda d: d.tick)

    starts = np.concatenate([[0], breaks]) if valid.size else np.zeros(0, np.int64)
    step_in_run = np.arange(valid.size) - np.repeat(starts, np.diff(np.concatenate([starts, [valid.size]])))

    t_valid = ticks[valid]
    t_next = ticks[valid + 1]
    target_now = hold(t_r, streams.target, t_valid)
    return Aligned(
        tick=valid.astype(np.int64),
        time_ns=t_valid,
        run=run_of.astype(np.int32),
        step=step_in_run.astype(np.int32),
        effector=interpolate(t_r, streams.effector, t_valid),
        target=target_now,
        action=hold(t_r, streams.target, t_next) - target_now,
        extra={k: interpolate(t_r, v, t_valid) for k, v in streams.extra.items()},
        frame_index={k: v[valid] for k, v in frames.items()},
        capture_ns={k: v[valid] for k, v in captures.items()},
        offset_ns={k: v[valid] for k, v in offsets.items()},
        grid_ticks=int(n_ticks),
        dropped=dropped,
    )
