"""Safety, on by default: the workspace clamp, the setpoint speed limit, the watchdog deadline and
the stop latches. The executor asks this module what may be sent; nothing else moves an arm.

The speed limit is set per second (`max_speed_m_s`) so that it means the same at every control
rate; one tick may move the setpoint at most ``max_speed_m_s / rate_hz`` (0.25 m/s is 0.05 m per
tick at the paper's 5 Hz, 0.025 m at a 10 Hz teleop rate). Every limit is checked when the config is
made: a zero, negative or NaN limit would divide by zero, invert moves or switch the limit off.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from ..errors import UsageError
from ..workspace import TARGET_X, TARGET_Y

LOW = np.array([TARGET_X[0], TARGET_Y[0]])
HIGH = np.array([TARGET_X[1], TARGET_Y[1]])


MAX_SPEED_CEILING_M_S = 1.0  # the xArm's Cartesian speed limit (1000 mm/s): nothing faster is meant


def _check_positive(value: object, what: str, ceiling: float = math.inf) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not 0 < value <= ceiling:
        bound = f" and at most {ceiling:g}" if math.isfinite(ceiling) else ""
        raise UsageError(f"{what} must be a finite number above 0{bound}, got {value!r}")


@dataclass(frozen=True)
class SafetyConfig:
    max_speed_m_s: float = 0.25  # fastest setpoint motion; per tick: this / control rate
    watchdog_grace: float = 0.5  # hold when the next action is this many tick periods late
    dry_run: bool = False  # compute and show actions, never move

    def __post_init__(self) -> None:
        _check_positive(self.max_speed_m_s, "--max-speed (m/s)", MAX_SPEED_CEILING_M_S)
        _check_positive(self.watchdog_grace, "watchdog grace (tick periods)")

    def step_m(self, rate_hz: float) -> float:
        """The longest setpoint move of one tick at `rate_hz`."""
        _check_positive(rate_hz, "control rate (Hz)")
        return self.max_speed_m_s / rate_hz


class Halt(enum.StrEnum):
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


def gate(target: np.ndarray, delta: np.ndarray, max_step_m: float) -> Gated:
    """The next setpoint for `delta` on the commanded `target`: step-limited (at most `max_step_m`,
    `SafetyConfig.step_m` of the rate), then clamped to the workspace."""
    delta = np.asarray(delta, float).reshape(2)
    if not np.all(np.isfinite(delta)):
        return Gated(np.asarray(target, float).copy(), False, False, rejected=True)
    norm = float(np.hypot(*delta))
    limited = norm > max_step_m
    if limited:
        delta = delta * (max_step_m / norm)
    wanted = np.asarray(target, float) + delta
    clamped_target = np.clip(wanted, LOW, HIGH)
    return Gated(clamped_target, limited, bool(np.any(clamped_target != wanted)))


def in_workspace(xy: np.ndarray, tol: float = 1e-9) -> bool:
    xy = np.asarray(xy, float)
    return bool(np.all(xy >= LOW - tol) and np.all(xy <= HIGH + tol))


def watchdog_timeout_ns(period_ns: int, config: SafetyConfig) -> int:
    return round(period_ns * (1.0 + config.watchdog_grace))
