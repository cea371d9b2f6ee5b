"""Teleoperation for `collect`: the operator's joystick-like input as a `Policy`, so collection runs
through the same runner, safety gate and recorder as a learned policy.

Input is a velocity direction per robot (-1..1 on each board axis, "up" = -x) set by the web page
(arrow keys / WASD, resent every 100 ms while held) or the terminal keyboard reader. An input older
than `hold_s` counts as released, so a lost connection stops the arm.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable

import numpy as np

from ..sim import constants as C
from .timebase import now_ns

KEYS = {"w": (-1, 0), "s": (1, 0), "a": (0, -1), "d": (0, 1),
        "\x1b[A": (-1, 0), "\x1b[B": (1, 0), "\x1b[D": (0, -1), "\x1b[C": (0, 1)}


class TeleopInput:
    """The latest velocity direction per robot (None = all robots), with its time."""

    def __init__(self, hold_s: float = 0.3):
        self.hold_ns = round(hold_s * 1e9)
        self._lock = threading.Lock()
        self._v: dict[str | None, tuple[np.ndarray, int]] = {}

    def set_velocity(self, robot: str | None, vx: float, vy: float) -> None:
        v = np.clip(np.array([vx, vy], float), -1.0, 1.0)
        with self._lock:
            self._v[robot if robot not in ("", "all") else None] = (v, now_ns())

    def velocity(self, robot: str) -> np.ndarray:
        now = now_ns()
        with self._lock:
            fresh = [(t, v) for key, (v, t) in self._v.items() if key in (robot, None) and now - t <= self.hold_ns]
        return max(fresh, key=lambda tv: tv[0])[1] if fresh else np.zeros(2)


class TeleopPolicy:
    """Turns the operator's direction into a delta per tick: speed (m/s) over the tick period."""

    observation_keys: tuple[str, ...] = ()
    image_size = (C.IMAGE_HEIGHT, C.IMAGE_WIDTH)

    def __init__(self, source: TeleopInput, robot: str, control_rate_hz: float, speed_m_s: float = 0.1):
        self.source, self.robot = source, robot
        self.control_rate_hz = control_rate_hz
        self.speed_m_s = speed_m_s
        self.instruction = ""

    def reset(self, instruction: str) -> None:
        self.instruction = instruction

    def set_instruction(self, text: str) -> None:
        self.instruction = text

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        v = self.source.velocity(self.robot)
        norm = float(np.hypot(*v))
        if norm > 1.0:
            v = v / norm
        return (v * self.speed_m_s / self.control_rate_hz).astype(np.float32)


def keyboard_loop(source: TeleopInput, on_key: Callable[[str], bool], stream=None) -> None:
    """Read single keys from a terminal (raw mode): WASD/arrows drive every robot; other keys go to
    `on_key`, which returns False to end the loop. Each key press drives for `hold_s` (terminal
    auto-repeat keeps a held key moving)."""
    stream = stream or sys.stdin
    import termios
    import tty

    fd = stream.fileno()
    old = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        while True:
            ch = stream.read(1)
            if ch == "\x1b":
                ch += stream.read(2)
            if ch.lower() in KEYS or ch in KEYS:
                source.set_velocity(None, *KEYS.get(ch.lower(), KEYS.get(ch)))
            elif not on_key(ch):
                return
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, old)
