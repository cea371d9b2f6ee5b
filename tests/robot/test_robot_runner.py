"""The real-time runner on simulated robots (real PyBullet worlds in child processes, real time).

Assertions are on tick counts and logged events with generous margins, never on wall-clock speed.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from ltdata.robot.events import EventLog
from ltdata.robot.runner import RobotRunner
from ltdata.robot.safety import HIGH, LOW, SafetyConfig, gate
from ltdata.robot.session import Session
from ltdata.robot.sim_arm import SimArm, SimConfig, SimWorld
from ltdata.robot.timebase import now_ns


class WordPolicy:
    """Moves along y by the instruction's last word (left/right/stay); 'stall' blocks act.

    Logs (start time, instruction) of every act, so tests can check what each tick followed."""

    control_rate_hz = 5.0
    image_size = (180, 320)
    observation_keys = ("rgb", "effector_target_translation")

    def __init__(self, step: float = 0.01):
        self.step = step
        self.instruction = ""
        self.calls: list[tuple[int, str]] = []
        self.unstall = threading.Event()

    def reset(self, instruction: str) -> None:
        self.instruction = instruction

    def set_instruction(self, text: str) -> None:
        self.instruction = text

    def act(self, observation):
        assert observation["rgb"].shape == (180, 320, 3)
        self.calls.append((now_ns(), self.instruction))
        word = self.instruction.split()[-1] if self.instruction else "stay"
        if word == "stall":
            self.unstall.wait(5.0)
        dy = {"left": -self.step, "right": self.step}.get(word, 0.0)
        return np.array([0.0, dy], np.float32)


def make_session(n: int, safety: SafetyConfig = SafetyConfig(), step: float = 0.01, instruction: str = "stay"):
    events = EventLog()
    runners, policies = [], []
    for i in range(n):
        world = SimWorld(f"r{i}", SimConfig(family=None, seed=i))
        policy = WordPolicy(step)
        policies.append(policy)
        runners.append(RobotRunner(world.name, SimArm(world), world.camera, policy, events, safety, instruction))
    session = Session(runners, events)
    session.start()
    return session, policies


def wait_ticks(runner: RobotRunner, n: int, timeout_s: float = 20.0) -> None:
    goal = runner.stats.ticks + n
    deadline = time.monotonic() + timeout_s
    while runner.stats.ticks < goal and time.monotonic() < deadline:
        time.sleep(0.02)
    assert runner.stats.ticks >= goal, f"{runner.name}: only {runner.stats.ticks} ticks"


def test_instruction_change_within_one_tick_two_robots():
    session, policies = make_session(2)
    try:
        a, b = session.robots["r0"], session.robots["r1"]
        wait_ticks(a, 3)
        y0 = a.arm.state().effector[1], b.arm.state().effector[1]
        first = session.instruct("move right", "r0", source="test")  # one robot by name
        wait_ticks(a, 6)
        second = session.instruct("go left")  # every robot
        wait_ticks(a, 6)
        wait_ticks(b, 2)
    finally:
        session.close()
    for policy, runner, entries in ((policies[0], a, (first, second)), (policies[1], b, (second,))):
        for entry in entries:
            # the first act that starts after the instruction already follows it ...
            after = [text for t, text in policy.calls if t > entry.time_ns]
            assert after and after[0] == entry.text
            # ... and it is the act of the first tick due after it, or of the next one the runner did
            # not skip (judged on the runner's schedule, not on how fast this machine is)
            before = [s.action for s in runner.sent if s.action.started_ns <= entry.time_ns]
            nxt = next(s.action for s in runner.sent if s.action.started_ns > entry.time_ns)
            assert nxt.tick_ns <= entry.time_ns + runner.period_ns or (before and nxt.tick > before[-1].tick + 1)
    # both robots obeyed the shared instruction; only r0 took the addressed one
    assert {text for _, text in policies[1].calls} == {"stay", "go left"}
    assert [e.text for e in session.timeline] == ["move right", "go left"]
    assert session.timeline[0].robots == ("r0",) and session.timeline[1].robots == ("r0", "r1")
    assert a.stats.instruction_to_action_ns and len(a.stats.instruction_to_action_ns) == 2
    # the arms moved as told: r0 right then left, r1 only left
    ys = [s.target[1] for s in a.sent]
    assert max(ys) > y0[0] + 0.02 and ys[-1] < max(ys) - 0.02
    assert b.sent[-1].target[1] < y0[1] - 0.005


def test_watchdog_holds_on_a_stalled_policy_and_releases():
    session, (policy,) = make_session(1, instruction="go right")
    runner = session.robots["r0"]
    try:
        wait_ticks(runner, 4)
        session.instruct("now stall")
        deadline = time.monotonic() + 10
        while runner.stats.watchdog_fires == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert runner.stats.watchdog_fires == 1 and runner.holding
        held = runner.target.copy()
        time.sleep(0.6)  # three more ticks stalled: still one firing, target unchanged
        assert runner.stats.watchdog_fires == 1
        assert np.allclose(runner.target, held)
        session.instruct("go left")
        policy.unstall.set()
        wait_ticks(runner, 4)
        assert not runner.holding
    finally:
        session.close()
    kinds = [e.kind for e in session.events.events]
    assert "watchdog" in kinds and "slow_step" in kinds
    assert runner.stats.skipped_ticks >= 2  # the stalled ticks were skipped, not queued
    eff = runner.arm.state().effector
    assert np.all(eff >= LOW - 0.01) and np.all(eff <= HIGH + 0.01)


def test_clamp_step_limit_estop_and_dry_run():
    # pure gate: a long step is shortened, a target past the edge is pulled back
    g = gate(np.array([0.3, 0.0]), np.array([0.3, 0.0]), 0.05)
    assert g.step_limited and np.allclose(g.target, [0.35, 0.0])
    g = gate(np.array([0.59, 0.3]), np.array([0.03, 0.03]), 0.05)
    assert g.clamped and np.allclose(g.target, HIGH)
    assert gate(np.array([0.3, 0.0]), np.array([np.nan, 0.0]), 0.05).rejected

    safety = SafetyConfig(max_speed_m_s=0.25)  # 0.05 m per tick at the policy's 5 Hz
    session, _ = make_session(1, safety=safety, step=0.09, instruction="push right")  # 0.09 m asked per tick
    runner = session.robots["r0"]
    try:
        assert runner.max_step_m == pytest.approx(0.05)
        wait_ticks(runner, 15)  # 0.75 m at 0.05 m per tick: past the +y edge from anywhere
        steps = np.diff([s.target for s in runner.sent], axis=0)
        assert np.all(np.hypot(steps[:, 0], steps[:, 1]) <= 0.05 + 1e-9)
        assert runner.stats.step_limited > 0 and runner.stats.clamped > 0
        assert np.isclose(runner.target[1], HIGH[1])
        session.emergency_stop()
        sent = runner.stats.actions_sent
        wait_ticks(runner, 3)
        assert runner.stats.actions_sent == sent and runner.stats.actions_dropped >= 2
        assert runner.resume()  # refused: an e-stop needs a confirmed clear first
        assert session.clear("r0", confirmed=False)
        assert session.clear("r0", confirmed=True) == ""
        assert runner.resume() == ""
        session.instruct("push left")
        wait_ticks(runner, 3)
        assert runner.stats.actions_sent > sent
    finally:
        session.close()

    session, _ = make_session(1, safety=SafetyConfig(dry_run=True), step=0.02, instruction="go right")
    runner = session.robots["r0"]
    try:
        start = runner.arm.state().effector.copy()
        wait_ticks(runner, 8)
        assert runner.target[1] > start[1] + 0.05  # the computed plan advanced ...
        assert np.allclose(runner.arm.state().target, start, atol=1e-3)  # ... the arm never moved
    finally:
        session.close()


@pytest.mark.parametrize("bad", ["@r9 hello", "/clear"])
def test_console_rejects_bad_commands(bad):
    from ltdata.errors import LtdataError
    from ltdata.robot.console import parse_command

    with pytest.raises(LtdataError):
        cmd = parse_command(bad)
        if cmd is not None and cmd.robot == "r9":
            Session([], EventLog()).instruct(cmd.text, cmd.robot)
