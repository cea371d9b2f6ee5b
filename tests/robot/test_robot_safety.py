"""Robot safety under failure: an SDK call that raises or kills the executor thread is a fault (the arm
is held, the status says why, an event is logged), safety limits are checked at start and set per
second, and a busy console port is refused before any robot starts. Real `XArm` adapters on fakes of
the SDK (tests/robot/robot_fakes.py); the CLI through typer's runner."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.errors import UsageError
from ltdata.robot.safety import SafetyConfig
from ltdata.robot.setup import RunSpec, run_session

from .robot_fakes import FakeXArmAPI, wait_for, xarm_session


class RaisesOnce(FakeXArmAPI):
    """`set_position` raises `error` once, on its `at`-th call (the SDK losing its socket mid-stream)."""

    def __init__(self, ip, error: BaseException, at: int = 4):
        super().__init__(ip)
        self.error, self.at, self.n = error, at, 0

    def set_position(self, *args, **kw):
        self.n += 1
        if self.n == self.at:
            raise self.error
        return super().set_position(*args, **kw)


def _assert_held(session, fake, why: str) -> None:
    runner = session.robots["x0"]
    wait_for(lambda: runner.halt.value == "fault", what="a fault")
    status = runner.status()
    assert status["halt"] == "fault" and why in status["reason"], status
    assert any(why in e.message and "held" in e.message for e in session.events.of("fault", "x0"))
    sent = runner.stats.actions_sent
    goal = fake._goal[:2].copy()
    time.sleep(0.6)  # three ticks: the policy still asks, nothing is sent, the arm stays where it was held
    assert runner.stats.actions_sent == sent
    assert np.allclose(fake._goal[:2], goal)
    assert np.allclose(goal, runner.target * 1000.0, atol=1e-6)  # hold re-targeted to where the arm was


def test_an_executor_that_raises_once_is_a_fault_that_holds_the_arm():
    fake = RaisesOnce("10.0.0.1", RuntimeError("set_position: socket closed"))
    session = xarm_session([fake, FakeXArmAPI("10.0.0.2")])
    try:
        other = session.robots["x1"]
        _assert_held(session, fake, "executor failed: RuntimeError: set_position: socket closed")
        sent = other.stats.actions_sent
        wait_for(lambda: other.stats.actions_sent > sent + 1, what="the other robot running on")
        assert other.halt.value == ""
        runner = session.robots["x0"]
        assert runner.resume()  # refused: a fault needs a confirmed clear
        assert session.clear("x0", confirmed=True) == ""
        assert runner.resume() == ""
        sent = runner.stats.actions_sent
        wait_for(lambda: runner.stats.actions_sent > sent + 1, what="actions after clear + resume")
        assert runner.status()["halt"] == "" and runner.status()["reason"] == ""
    finally:
        session.close()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the thread's death is the point
def test_a_dead_executor_thread_is_noticed_by_the_monitor():
    # SystemExit (an SDK calling sys.exit) ends a thread silently: only the monitor can tell
    fake = RaisesOnce("10.0.0.1", SystemExit("xarm sdk exit"))
    session = xarm_session([fake])
    try:
        _assert_held(session, fake, "control thread exec-x0 stopped")
        reply = session.clear("x0", confirmed=True)
        assert "stopped" in reply and "start it again" in reply  # never re-enabled without an executor
        assert session.robots["x0"].halt.value == "fault"
    finally:
        session.close()


@pytest.mark.parametrize("bad", [-0.1, 0.0, math.nan, math.inf, 5.0])
def test_speed_limits_are_checked_when_made(bad):
    with pytest.raises(UsageError, match="--max-speed"):
        SafetyConfig(max_speed_m_s=bad)
    with pytest.raises(UsageError, match="watchdog"):
        SafetyConfig(watchdog_grace=bad if bad != 5.0 else -1.0)


def test_the_step_limit_is_per_second_at_any_rate():
    safety = SafetyConfig(max_speed_m_s=0.25)
    assert safety.step_m(5.0) == pytest.approx(0.05) and safety.step_m(10.0) == pytest.approx(0.025)
    fake = FakeXArmAPI("10.0.0.1")
    session = xarm_session([fake], safety=SafetyConfig(max_speed_m_s=0.1), delta=(0.0, 0.09))  # asks 0.45 m/s
    try:
        runner = session.robots["x0"]
        wait_for(lambda: runner.stats.actions_sent >= 6, what="six actions")
        targets = np.array([s.target for s in runner.sent])
    finally:
        session.close()
    steps = np.hypot(*np.diff(targets, axis=0).T)
    assert runner.max_step_m == pytest.approx(0.02)  # 0.1 m/s at 5 Hz
    assert np.all(steps <= 0.02 + 1e-9) and np.allclose(steps[:3], 0.02)
    assert runner.stats.step_limited >= 6


@pytest.mark.parametrize("value", ["-0.05", "0", "nan", "inf"])
def test_cli_refuses_a_bad_max_step_with_one_line(value):
    res = CliRunner().invoke(app, ["run", "--policy", "random", "--robot", "sim", "--no-web", "--no-terminal",
                                   "--duration", "1", "--max-step", value], env={"COLUMNS": "40"})
    assert res.exit_code == 2, res.output
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "--max-speed (m/s) must be a finite number above 0" in lines[0], res.output
    assert "Traceback" not in res.output


def test_cli_refuses_other_impossible_numbers(tmp_path):
    for args in (["--rate", "0"], ["--camera-latency", "-1"], ["--rate", "nan"]):
        res = CliRunner().invoke(app, ["run", "--policy", "random", "--robot", "sim", "--no-web", "--no-terminal",
                                       "--duration", "1", *args])
        assert res.exit_code == 2 and "must be a finite number" in res.output, (args, res.output)
    res = CliRunner().invoke(app, ["collect", "--robot", "xarm:10.0.0.9", "--camera", "opencv:0", "--out",
                                   str(tmp_path / "raw"), "--max-step", "0"])
    assert res.exit_code == 2 and "--max-speed" in res.output, res.output
    assert not (tmp_path / "raw").exists()


def test_a_busy_port_is_refused_before_any_robot_starts(tmp_path, monkeypatch):
    from ltdata.robot import sim_arm

    started = []
    monkeypatch.setattr(sim_arm.SimWorld, "start", lambda self: started.append(self.name))  # a spy: must not run
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        with pytest.raises(UsageError, match=f"127.0.0.1:{port} is already in use"):
            run_session(RunSpec(robots=["sim"]), record_dir=tmp_path / "raw", web_port=port, terminal=False,
                        duration_s=1, say=lambda s: None)
        res = CliRunner().invoke(app, ["run", "--policy", "random", "--robot", "sim", "--no-terminal",
                                       "--duration", "1", "--port", str(port), "--record", str(tmp_path / "raw")])
    assert res.exit_code == 2 and "already in use" in res.output and "--port 0" in res.output, res.output
    assert "Traceback" not in res.output
    assert started == [] and not (tmp_path / "raw").exists()  # no world spawned, nothing recorded
