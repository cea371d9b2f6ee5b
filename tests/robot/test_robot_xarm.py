"""The xArm adapter against a fake of the SDK's `XArmAPI`, written from the SDK's documented
behaviour (xarm/wrapper/xarm_api.py docstrings, xarm/x3/code.py): a test double of a third-party
SDK, in tests only. Hardware is not here."""

from __future__ import annotations

import time

import numpy as np

from ltdata.robot.events import EventLog
from ltdata.robot.runner import RobotRunner
from ltdata.robot.session import Session
from ltdata.robot.xarm import STREAM_MODE, XArm, XArmConfig

from .robot_fakes import NOT_CONNECTED, SAFETY_BOUNDARY, ConstantPolicy, FakeXArmAPI, FilmedCamera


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
        assert fake.mode == STREAM_MODE and fake.enabled
        assert fake.calls[:3] == ["motion_enable", "set_mode", "set_state"]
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
    cam = FilmedCamera("x")
    runner = RobotRunner("x", arm, cam, ConstantPolicy((0.0, 0.05)), events)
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
        report = session.emergency_stop("test")
        assert report.stopped == ("x",) and not report.failed
        assert fake.state == 4 and not arm.state().ready
        assert arm.send_target(np.array([0.3, 0.0])) == -9
    finally:
        cam.stop()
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
