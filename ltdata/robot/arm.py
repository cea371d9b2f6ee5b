"""What the runner knows about an arm: its state and four commands, in the board plane (metres)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class ArmState:
    time_ns: int  # monotonic host time of the sample
    effector: np.ndarray  # (2,) measured effector xy
    target: np.ndarray  # (2,) commanded target xy
    error_code: int = 0  # controller error (0 = none); the arm does not move while set
    warn_code: int = 0
    connected: bool = True
    ready: bool = True  # enabled and in the streaming mode: it accepts setpoints

    @property
    def fault(self) -> str:
        """Why the arm cannot take setpoints, or '' when it can."""
        if not self.connected:
            return "disconnected"
        if self.error_code:
            return f"error {self.error_code}"
        if not self.ready:
            return "not ready (stopped or not enabled)"
        return ""


class Arm(Protocol):
    name: str
    kind: str  # "sim" | "xarm"

    def start(self) -> None:
        """Connect, enable and enter the streaming mode."""

    def state(self) -> ArmState:
        """The latest state; cheap (a cached report), callable at 100 Hz."""

    def send_target(self, xy: np.ndarray) -> int:
        """Stream one absolute setpoint (already clamped); 0 or an error code."""

    def hold(self) -> np.ndarray:
        """Stop where the effector is now; returns the new commanded target."""

    def emergency_stop(self) -> None:
        """Stop at once; the arm stays unready until `recover`."""

    def recover(self) -> str:
        """Clear errors and re-enable (only on operator confirmation); '' or why it failed."""

    def describe(self, code: int, kind: str = "error") -> str:
        """A code in words: kind "error"/"warning" (controller codes) or "api" (a command's return code)."""

    def close(self) -> None: ...
