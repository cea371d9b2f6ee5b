"""Safety, on by default: the workspace clamp, the per-tick step limit, the watchdog deadline and
the stop latches. The executor asks this module what may be sent; nothing else moves an arm."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from ..workspace import TARGET_X, TARGET_Y

LOW = np.array([TARGET_X[0], TARGET_Y[0]])
HIGH = np.array([TARGET_X[1], TARGET_Y[1]])


@dataclass(frozen=True)
class SafetyConfig:
    max_step_m: float = 0.05  # longest setpoint move per tick (a 5 Hz tick: 0.25 m/s)
    watchdog_grace: float = 0.5  # hold when the next action is this many tick periods late
    dry_run: bool = False  # compute and show actions, never move


class Halt(str, enum.Enum):
    """Why an arm is not following the policy (none: it is)."""

    NONE = ""
    STOPPED = "stopped"  # operator stop: `resume` continues
    ESTOP = "e-stopped"  # emergency stop: needs `clear` (confirmed) before resume
    FAULT = "fault"  # arm error/disconnect: needs `clear` (confirmed)


@dataclass(frozen=True)
class Gated:
    target: np.ndarray  # what may be commanded
    step_limited: bool  # the action was longer than max_step_m and was shortened
    clamped: bool  # the target left the workspace and was pulled back
    rejected: bool = False  # the action was not finite: nothing moves


def gate(target: np.ndarray, delta: np.ndarray, config: SafetyConfig) -> Gated:
    """The next setpoint for `delta` on the commanded `target`: step-limited, then clamped."""
    delta = np.asarray(delta, float).reshape(2)
    if not np.all(np.isfinite(delta)):
        return Gated(np.asarray(target, float).copy(), False, False, rejected=True)
    norm = float(np.hypot(*delta))
    limited = norm > config.max_step_m
    if limited:
        delta = delta * (config.max_step_m / norm)
    wanted = np.asarray(target, float) + delta
    clamped_target = np.clip(wanted, LOW, HIGH)
    return Gated(clamped_target, limited, bool(np.any(clamped_target != wanted)))


def in_workspace(xy: np.ndarray, tol: float = 1e-9) -> bool:
    xy = np.asarray(xy, float)
    return bool(np.all(xy >= LOW - tol) and np.all(xy <= HIGH + tol))


def watchdog_timeout_ns(period_ns: int, config: SafetyConfig) -> int:
    return round(period_ns * (1.0 + config.watchdog_grace))
