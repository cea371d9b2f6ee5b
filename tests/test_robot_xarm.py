"""The xArm adapter against a fake of the SDK's `XArmAPI`, written from the SDK's documented
behaviour (xarm/wrapper/xarm_api.py docstrings, xarm/x3/code.py): a test double of a third-party
SDK, in tests only. Hardware is not here."""

from __future__ import annotations

import time

import numpy as np

from ltdata.robot.runner import EventLog, RobotRunner, Session
from ltdata.robot.xarm import STREAM_MODE, XArm, XArmConfig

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


def _arm(**kw) -> tuple[XArm, FakeXArmAPI]:
    fakes = []

    def factory(ip):
        fakes.append(FakeXArmAPI(ip, **kw))
        return fakes[-1]

    arm = XArm("x", XArmConfig(ip="10.0.0.2", speed_mm_s=500.0), api_factory=factory)
    arm.start()
    return arm, fakes[0]


def test_start_enables_mode7_and_streams_replacing_targets():
    arm, fake = _arm()
    try:
        assert fake.mode == STREAM_MODE and fake.enabled and fake.calls[:3] == ["motion_enable", "set_mode", "set_state"]
        assert arm.state().ready and np.allclose(arm.state().effector, [0.35, 0.0])
        assert arm.send_target(np.array([0.40, 0.05])) == 0
        assert arm.send_target(np.array([0.36, -0.02])) == 0  # replaces the first before it is reached
        assert np.allclose(fake._goal[:2], [360.0, -20.0]) and fake._goal[2] == 145.0
        time.sleep(0.3)
        assert np.allclose(arm.state().effector, [0.36, -0.02], atol=1e-3)
        fake._goal[:2] = [500.0, 100.0]  # moving away ...
        time.sleep(0.05)
        held = arm.hold()  # ... hold re-targets to where the arm is now
        assert np.allclose(fake._goal[:2], held * 1000.0)
    finally:
        arm.close()
    assert not fake.connected


def test_errors_surface_and_clear_only_on_confirmation():
    arm, fake = _arm(boundary_mm=((100.0, 700.0), (-100.0, 100.0)))  # a tighter firmware fence than ours
    events = EventLog()
    from ltdata.robot.cameras import FrameHub

    cam = FrameHub("x", 0.0)

    class Push:
        control_rate_hz, image_size, observation_keys = 5.0, (4, 4), ()

        def reset(self, text):
            pass

        def set_instruction(self, text):
            pass

        def act(self, obs):
            return np.array([0.0, 0.05], np.float32)

    import threading

    stop = threading.Event()

    def film():
        while not stop.is_set():
            cam.publish(np.zeros((4, 4, 3), np.uint8), time.monotonic_ns())
            time.sleep(0.03)

    threading.Thread(target=film, daemon=True).start()
    runner = RobotRunner("x", arm, cam, Push(), events)
    runner.arm.start = lambda: None  # already started above
    session = Session([runner], events)
    session.start()
    try:
        deadline = time.monotonic() + 10
        while not any("35" in e.message for e in events.of("fault")) and time.monotonic() < deadline:
            time.sleep(0.02)
        fault = " | ".join(e.message for e in events.of("fault"))
        assert "35" in fault and "Safety Boundary" in fault  # the SDK's own words
        assert fake.error_code == SAFETY_BOUNDARY and runner.halt.value == "fault"
        sent = runner.stats.actions_sent
        time.sleep(0.5)
        assert runner.stats.actions_sent == sent  # nothing is sent while faulted
        assert "clean_error" not in fake.calls  # never without the operator
        assert session.clear("x", confirmed=False) and fake.error_code == SAFETY_BOUNDARY
        assert session.clear("x", confirmed=True) == ""
        assert fake.error_code == 0 and fake.mode == STREAM_MODE and fake.state in (1, 2)
        # a disconnect is a fault too; clear reconnects
        fake.connected = False
        deadline = time.monotonic() + 5
        while "disconnected" not in " ".join(e.message for e in events.of("fault")) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert any("disconnected" in e.message for e in events.of("fault"))
        assert arm.send_target(np.array([0.3, 0.0])) == NOT_CONNECTED
        assert session.clear("x", confirmed=True) == "" and fake.connected
        # e-stop: state 4 on the controller, nothing moves until clear + resume
        session.emergency_stop("x")
        assert fake.state == 4 and not arm.state().ready
        assert arm.send_target(np.array([0.3, 0.0])) == -9
    finally:
        stop.set()
        session.close()


def test_offline_sdk_object_reports_not_connected():
    from ltdata.errors import LtdataError

    class Offline(FakeXArmAPI):
        def connect(self):
            return NOT_CONNECTED

    arm = XArm("x", XArmConfig(ip="10.0.0.9"), api_factory=Offline)
    try:
        arm.start()
    except LtdataError as exc:
        assert "cannot connect" in str(exc)
    else:
        raise AssertionError("start must fail when the arm is unreachable")
