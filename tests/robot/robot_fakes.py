"""Test doubles for robot tests: a fake of the xArm SDK's `XArmAPI` written from the SDK's documented
behaviour (xarm/wrapper/xarm_api.py docstrings, xarm/x3/code.py), a camera fed by a thread and a
constant-action policy. Third-party hardware and its SDK are not here; our own code is never faked.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from ltdata.robot.cameras import FrameHub
from ltdata.robot.events import EventLog
from ltdata.robot.runner import RobotRunner
from ltdata.robot.safety import SafetyConfig
from ltdata.robot.session import Session
from ltdata.robot.xarm import XArm, XArmConfig

NOT_CONNECTED, NOT_READY, HAS_ERROR = -1, -2, 1  # APIState / UxbusState return codes
SAFETY_BOUNDARY = 35  # controller error C35, "Safety Boundary Limit"


class FakeXArmAPI:
    """Modes take effect on set_state(0); motion needs motion_enable; every call returns -1 when
    disconnected; set_position(wait=False) replaces the running target and the tool moves towards it
    at `speed`; a target past the boundary raises C35 and stops the arm (state 4) until
    clean_error + motion_enable + set_state(0); emergency_stop sets state 4."""

    def __init__(self, ip: str, boundary_mm=((100.0, 700.0), (-400.0, 400.0))):
        self.ip = ip
        self.connected = False
        self.mode, self.state = 0, 4
        self._pending_mode = 0
        self.enabled = False
        self.error_code, self.warn_code = 0, 0
        self._pos = np.array([350.0, 0.0, 145.0, 180.0, 0.0, 0.0])
        self._goal = self._pos.copy()
        self._speed = 100.0
        self._t = time.monotonic()
        self.boundary = boundary_mm
        self.calls: list[str] = []

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self._t = now - self._t, now
        if self.state in (1, 2) and self.error_code == 0:
            d = self._goal[:3] - self._pos[:3]
            n = float(np.linalg.norm(d))
            step = min(n, self._speed * dt)
            if n > 0:
                self._pos[:3] += d / n * step
            self.state = 1 if n - step > 1e-6 else 2

    @property
    def position(self):
        self._advance()
        return list(self._pos)

    def connect(self):
        self.connected = True
        return 0

    def disconnect(self):
        self.connected = False

    def _gate(self, name: str) -> int | None:
        self.calls.append(name)
        return None if self.connected else NOT_CONNECTED

    def motion_enable(self, enable=True, servo_id=None):
        if (c := self._gate("motion_enable")) is not None:
            return c
        self.enabled = bool(enable)
        return 0

    def set_mode(self, mode=0, detection_param=0):
        if (c := self._gate("set_mode")) is not None:
            return c
        self._pending_mode = mode
        return 0

    def set_state(self, state=0):
        if (c := self._gate("set_state")) is not None:
            return c
        if state == 0:
            if self.error_code or not self.enabled:
                return HAS_ERROR if self.error_code else NOT_READY
            self.mode, self.state = self._pending_mode, 2
        else:
            self.state = state
        return 0

    def clean_error(self):
        if (c := self._gate("clean_error")) is not None:
            return c
        self.error_code = 0
        return 0

    def clean_warn(self):
        if (c := self._gate("clean_warn")) is not None:
            return c
        self.warn_code = 0
        return 0

    def emergency_stop(self):
        self._gate("emergency_stop")
        self.state = 4

    def set_position(self, x=None, y=None, z=None, roll=None, pitch=None, yaw=None, speed=None, mvacc=None,
                     is_radian=None, wait=False, **kwargs):
        if (c := self._gate("set_position")) is not None:
            return c
        assert wait is False, "the runner must never block on a move"
        if self.error_code:
            return HAS_ERROR
        if self.state not in (1, 2) or not self.enabled:
            return NOT_READY
        (x0, x1), (y0, y1) = self.boundary
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            self.error_code, self.state = SAFETY_BOUNDARY, 4
            return HAS_ERROR
        self._advance()
        self._goal = np.array([x, y, z, roll, pitch, yaw], float)  # replaces the running target
        self._speed = speed or self._speed
        return 0


class ConstantPolicy:
    """Asks for the same delta every tick (5 Hz, tiny images)."""

    control_rate_hz, image_size, observation_keys = 5.0, (4, 4), ()

    def __init__(self, delta=(0.0, 0.01)):
        self.delta = np.asarray(delta, np.float32)

    def reset(self, text):
        pass

    def set_instruction(self, text):
        pass

    def act(self, obs):
        return self.delta.copy()


class FilmedCamera(FrameHub):
    """A FrameHub a thread feeds with black 4x4 frames at ~30 Hz until `stop`."""

    def __init__(self, name: str):
        super().__init__(name, 0.0)
        self._stop = threading.Event()
        threading.Thread(target=self._film, daemon=True).start()

    def _film(self):
        while not self._stop.is_set():
            self.publish(np.zeros((4, 4, 3), np.uint8), time.monotonic_ns())
            time.sleep(0.03)

    def stop(self):
        self._stop.set()


def xarm_session(fakes: list[FakeXArmAPI], safety: SafetyConfig = SafetyConfig(), delta=(0.0, 0.01)):
    """A started `Session` of real `XArm` adapters (names x0, x1, ...) over the given fake SDK objects."""
    events = EventLog()
    runners, cams = [], []
    for i, fake in enumerate(fakes):
        arm = XArm(f"x{i}", XArmConfig(ip=fake.ip, speed_mm_s=500.0), api_factory=lambda ip, f=fake: f)
        cams.append(FilmedCamera(f"x{i}"))
        runners.append(RobotRunner(f"x{i}", arm, cams[-1], ConstantPolicy(delta), events, safety))
    session = Session(runners, events)
    session.start()
    closing = session.close

    def close():
        try:
            closing()
        finally:
            for c in cams:
                c.stop()

    session.close = close
    return session


def wait_for(cond, timeout_s: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert cond(), f"timed out waiting for {what}"
