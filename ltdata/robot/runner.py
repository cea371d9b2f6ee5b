"""The real-time runner: per robot an inference loop and an executor, under one operator session.

Per robot, three things run concurrently and never wait on each other:
  camera     publishes frames as they arrive (cameras.py; the sim world thread for `--robot sim`)
  inference  at every tick of the policy's control rate: applies the newest instruction, reads the
             latest frame and arm state, calls `policy.act`, hands the action to the executor.
             A step that overruns is logged and the missed ticks are skipped, never queued.
  executor   sends each action as a safety-gated absolute setpoint (target + delta); when no action
             arrives within the watchdog deadline it holds the arm where it is.
A control thread that fails is a fault (the arm is held, the status says why); the session's monitor
(session.py, which routes the operator's commands to one robot or all) notices a thread that died.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import LtdataError
from ..policy.protocol import Policy
from ..schema import EFFECTOR, EFFECTOR_TARGET, SIM_INSTRUCTION, SIM_RGB
from ..sim.instructions import encode_instruction
from .arm import Arm
from .cameras import FrameHub, resize_for_policy
from .events import EventLog
from .safety import HIGH, LOW, Halt, SafetyConfig, gate, in_workspace, watchdog_timeout_ns
from .timebase import now_ns, sleep_until

MAX_SAMPLES = 100_000  # timing samples kept per robot for the summary
MONITOR_PERIOD_S = 0.1  # how often the session checks that every control thread is alive


@dataclass(frozen=True)
class Action:
    tick: int
    tick_ns: int  # when this tick was due
    started_ns: int  # when inference started
    done_ns: int
    delta: np.ndarray
    frame_capture_ns: int
    instruction_seq: int  # which instruction the policy followed


@dataclass
class Sent:
    """One executed action: what was asked, what was commanded."""

    action: Action
    sent_ns: int
    target: np.ndarray
    step_limited: bool
    clamped: bool


@dataclass
class RobotStats:
    ticks: int = 0
    slow_steps: int = 0
    skipped_ticks: int = 0
    stale_frames: int = 0
    watchdog_fires: int = 0
    actions_sent: int = 0
    actions_dropped: int = 0  # arrived while halted
    step_limited: int = 0
    clamped: int = 0
    tick_error_ns: deque = field(default_factory=lambda: deque(maxlen=MAX_SAMPLES))
    instruction_to_action_ns: deque = field(default_factory=lambda: deque(maxlen=MAX_SAMPLES))
    camera_to_action_ns: deque = field(default_factory=lambda: deque(maxlen=MAX_SAMPLES))
    inference_ns: deque = field(default_factory=lambda: deque(maxlen=MAX_SAMPLES))


class RobotRunner:
    """One robot: its policy, camera, arm, safety state and the two control threads."""

    def __init__(self, name: str, arm: Arm, camera: FrameHub, policy: Policy, events: EventLog,
                 safety: SafetyConfig = SafetyConfig(), instruction: str = "", max_frame_age_s: float = 0.5):
        self.name, self.arm, self.camera, self.policy, self.events = name, arm, camera, policy, events
        self.safety = safety
        self.period_ns = round(1e9 / policy.control_rate_hz)
        self.max_step_m = safety.step_m(policy.control_rate_hz)
        self.watchdog_ns = watchdog_timeout_ns(self.period_ns, safety)
        self.max_frame_age_ns = round(max_frame_age_s * 1e9)
        self.stats = RobotStats()
        self.halt = Halt.NONE
        self.reason = ""  # why it is halted, in words (status and page show it)
        self.holding = False  # the watchdog holds the arm until the next action
        self.target = np.zeros(2)  # the commanded setpoint (virtual in dry-run)
        self.last_action: Sent | None = None
        self.sent: deque[Sent] = deque(maxlen=MAX_SAMPLES)
        self._instr_lock = threading.Lock()
        self._instr_seq = 0
        self._instr_submitted: dict[int, int] = {0: now_ns()}
        self._pending_instruction: str | None = instruction
        self.instruction = instruction  # what the policy follows now
        self._active_seq = 0
        self._first_sent_seq = -1
        self._cond = threading.Condition()
        self._action: Action | None = None
        self._running = threading.Event()
        self._threads: list[threading.Thread] = []
        self._fault_seen = ""
        self._warn_seen = 0
        self._dead: set[str] = set()  # control threads the monitor found stopped

    # --- operator commands (any thread) --------------------------------------------------------
    def set_instruction(self, text: str) -> int:
        """Queue new language; the next tick's `act` follows it. Returns its sequence number."""
        encode_instruction(text)  # refuse what the observation cannot carry, now, not in the loop
        with self._instr_lock:
            self._instr_seq += 1
            self._instr_submitted[self._instr_seq] = now_ns()
            self._pending_instruction = text
            return self._instr_seq

    def stop_motion(self, reason: str = "operator stop") -> None:
        if self.halt == Halt.NONE:
            self.halt, self.reason = Halt.STOPPED, reason
        self._hold()
        self.events.add(self.name, "stop", reason)

    def resume(self) -> str:
        if self.halt in (Halt.ESTOP, Halt.FAULT):
            return f"{self.name} is {self.halt.value} ({self.reason}): clear it first (confirmed)"
        self._resync()
        self.halt, self.reason = Halt.NONE, ""
        self.events.add(self.name, "info", "resumed")
        return ""

    def latch_estop(self, source: str) -> None:
        """From now on the executor sends nothing (instant; the SDK stop follows)."""
        self.halt, self.reason = Halt.ESTOP, f"e-stop ({source})"

    def emergency_stop(self, source: str = "api") -> str:
        """Latch, then the arm's own e-stop; '' or why the SDK call failed (reported, never raised)."""
        self.latch_estop(source)
        try:
            self.arm.emergency_stop()
        except Exception as exc:  # noqa: BLE001 - one arm's failure must not keep the others moving
            why = f"{type(exc).__name__}: {exc}"
            self.reason = f"e-stop ({source}) FAILED: {why}"
            self.events.add(self.name, "fault", f"EMERGENCY STOP FAILED: {why}; use the hardware e-stop")
            return why
        self.events.add(self.name, "stop", f"EMERGENCY STOP ({source})")
        return ""

    def clear(self, confirmed: bool) -> str:
        """clean_error + re-enable, only when the operator confirmed; the arm then stays stopped."""
        if not confirmed:
            return "clearing errors re-enables the arm: confirm it"
        if self._dead:
            return (f"{self.name}: control thread(s) {', '.join(sorted(self._dead))} stopped; end the session "
                    "and start it again")
        why = self.arm.recover()
        if why:
            self.events.add(self.name, "fault", f"clear failed: {why}")
            return why
        self.halt, self.reason = Halt.STOPPED, "cleared; resume to continue"
        self._fault_seen = ""
        self._resync()
        self.events.add(self.name, "info", "errors cleared and re-enabled; `resume` to continue")
        return ""

    # --- lifecycle -------------------------------------------------------------------------------
    def prepare(self) -> None:
        """Connect the arm, wait for the camera and check the start pose (before any tick runs)."""
        self.arm.start()
        self._wait_for_camera()
        state = self.arm.state()
        if not state.connected:
            raise LtdataError(f"{self.name}: arm disconnected at start")
        if not in_workspace(state.effector, tol=0.005):
            x, y = state.effector
            raise LtdataError(f"{self.name}: effector at ({x:.3f}, {y:.3f}) m is outside "
                              "the workspace (ltdata/workspace.py); jog it inside before running")
        self._resync()

    def run(self, t0_ns: int) -> None:
        """Start the inference and executor threads; tick k is due at t0_ns + k periods."""
        self._running.set()
        self._threads = [threading.Thread(target=self._inference_loop, args=(t0_ns,), name=f"infer-{self.name}",
                                          daemon=True),
                         threading.Thread(target=self._executor_loop, name=f"exec-{self.name}", daemon=True)]
        for t in self._threads:
            t.start()

    def _wait_for_camera(self, timeout_s: float = 5.0) -> None:
        deadline = now_ns() + round(timeout_s * 1e9)
        while self.camera.latest() is None and now_ns() < deadline:
            sleep_until(now_ns() + 10_000_000)
        if self.camera.latest() is None:
            self.events.add(self.name, "stale_camera", f"no camera frame within {timeout_s:g} s of start")

    def close(self) -> None:
        self._running.clear()
        with self._cond:
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout=3.0)
        if self.halt == Halt.NONE:
            self._hold()
        self.arm.close()

    def _resync(self) -> None:
        self.target = np.clip(self.arm.state().effector.copy(), LOW, HIGH)
        self.holding = False

    def _hold(self) -> None:
        if not self.safety.dry_run:
            try:
                self.target = self.arm.hold()
            except Exception as exc:  # noqa: BLE001 - a failed hold must be reported, never swallowed
                self.events.add(self.name, "error", f"hold failed: {exc}")

    def fault(self, why: str) -> None:
        """Stop following the policy and hold the arm until the operator clears it (an e-stop stays one)."""
        if self.halt == Halt.FAULT and self.reason == why:
            return
        if self.halt != Halt.ESTOP:
            self.halt, self.reason = Halt.FAULT, why
        self._hold()
        self.events.add(self.name, "fault", f"{why}; the arm is held; `clear {self.name}` (confirmed), then resume")

    def check_threads(self) -> None:
        """The monitor's check: a control thread that stopped while the robot runs is a fault."""
        if not self._running.is_set():
            return
        for t in self._threads:
            if not t.is_alive() and t.name not in self._dead:
                self._dead.add(t.name)
                self.fault(f"control thread {t.name} stopped")

    # --- inference --------------------------------------------------------------------------------
    def _observation(self, frame, state) -> dict[str, np.ndarray]:
        return {
            SIM_RGB: resize_for_policy(frame.rgb, tuple(self.policy.image_size)),
            EFFECTOR.sim: state.effector.astype(np.float32),
            EFFECTOR_TARGET.sim: self.target.astype(np.float32),
            SIM_INSTRUCTION: encode_instruction(self.instruction),
        }

    def _take_instruction(self) -> None:
        with self._instr_lock:
            text, self._pending_instruction = self._pending_instruction, None
            seq = self._instr_seq
        if text is None:
            return
        if self.stats.ticks == 0:
            self.policy.reset(text)
        else:
            self.policy.set_instruction(text)
        self.instruction, self._active_seq = text, seq

    def _inference_loop(self, t0: int) -> None:
        period = self.period_ns
        k = 0
        while self._running.is_set():
            due = t0 + k * period
            sleep_until(due)
            if not self._running.is_set():
                return
            started = now_ns()
            self.stats.tick_error_ns.append(started - due)
            try:
                self._take_instruction()
                self._tick(k, due, started)
            except Exception as exc:  # noqa: BLE001 - a failing policy stops its robot, loudly
                self.stop_motion(f"policy failed: {type(exc).__name__}: {exc}")
                self.events.add(self.name, "error", f"policy failed at tick {k}: {exc}")
            self.stats.ticks += 1
            late = now_ns() - t0
            nxt = max(k + 1, -(-late // period))  # the first tick not already past
            if nxt > k + 1:
                self.stats.skipped_ticks += nxt - k - 1
            k = nxt

    def _tick(self, k: int, due: int, started: int) -> None:
        frame = self.camera.latest()
        if frame is None or started - frame.capture_ns > self.max_frame_age_ns:
            self.stats.stale_frames += 1
            if self.stats.stale_frames in (1, 10) or self.stats.stale_frames % 100 == 0:
                age = ("no frame yet" if frame is None
                       else f"latest frame {(started - frame.capture_ns) / 1e6:.0f} ms old")
                self.events.add(self.name, "stale_camera", f"tick {k} skipped: {age} (x{self.stats.stale_frames})")
            return
        delta = np.asarray(self.policy.act(self._observation(frame, self.arm.state())), np.float64).reshape(2)
        done = now_ns()
        self.stats.inference_ns.append(done - started)
        if done - started > self.period_ns:
            self.stats.slow_steps += 1
            self.events.add(self.name, "slow_step", f"tick {k}: inference took {(done - started) / 1e6:.0f} ms "
                            f"(> {self.period_ns / 1e6:.0f} ms); missed ticks are skipped, not queued")
        with self._cond:
            self._action = Action(k, due, started, done, delta, frame.capture_ns, self._active_seq)
            self._cond.notify_all()

    # --- executor ---------------------------------------------------------------------------------
    def _executor_loop(self) -> None:
        last = now_ns()
        while self._running.is_set():
            try:
                last = self._executor_step(last)
            except Exception as exc:  # noqa: BLE001 - an SDK call that raises is a fault, never a dead thread
                self.fault(f"executor failed: {type(exc).__name__}: {exc}")
                time.sleep(MONITOR_PERIOD_S)  # a call that keeps raising must not spin
                last = now_ns()

    def _executor_step(self, last: int) -> int:
        """Wait for the next action (or the watchdog deadline) and act on it; returns the new `last`."""
        with self._cond:
            deadline = last + self.watchdog_ns
            while self._action is None and self._running.is_set():
                left = deadline - now_ns()
                if left <= 0:
                    break
                self._cond.wait(min(left / 1e9, 0.02))
            action, self._action = self._action, None
        if not self._running.is_set():
            return last
        self._watch_arm()
        now = now_ns()
        if action is None:
            if not self.holding and self.halt == Halt.NONE:
                self.stats.watchdog_fires += 1
                self.holding = True
                self._hold()
                self.events.add(self.name, "watchdog", f"no action for {(now - last) / 1e6:.0f} ms "
                                f"(> {self.watchdog_ns / 1e6:.0f} ms): holding position")
            return now
        self._execute(action)
        return now

    def _execute(self, action: Action) -> None:
        if self.halt != Halt.NONE:
            self.stats.actions_dropped += 1
            return
        if self.holding:
            self.holding = False
            self.events.add(self.name, "info", "actions flow again: watchdog released")
        g = gate(self.target, action.delta, self.max_step_m)
        if g.rejected:
            self.events.add(self.name, "error", f"tick {action.tick}: non-finite action {action.delta} ignored")
            return
        if not self.safety.dry_run:
            code = self.arm.send_target(g.target)
            if code != 0:
                self.events.add(self.name, "fault", f"setpoint refused: {self.arm.describe(code, 'api')}")
                return
        sent_ns = now_ns()
        self.target = g.target
        self.stats.actions_sent += 1
        self.stats.step_limited += g.step_limited
        self.stats.clamped += g.clamped
        self.stats.camera_to_action_ns.append(sent_ns - action.frame_capture_ns)
        if action.instruction_seq > self._first_sent_seq:
            self._first_sent_seq = action.instruction_seq
            submitted = self._instr_submitted.get(action.instruction_seq)
            if submitted is not None and action.instruction_seq > 0:
                self.stats.instruction_to_action_ns.append(sent_ns - submitted)
        sent = Sent(action, sent_ns, g.target.copy(), g.step_limited, g.clamped)
        self.sent.append(sent)
        self.last_action = sent

    def _watch_arm(self) -> None:
        """Surface arm errors/warnings; a fault halts the robot until the operator clears it."""
        state = self.arm.state()
        fault = state.fault
        if fault and fault != self._fault_seen:
            self._fault_seen = fault
            detail = f": {self.arm.describe(state.error_code)}" if state.error_code else ""
            if self.halt != Halt.ESTOP:
                self.halt, self.reason = Halt.FAULT, f"arm {fault}"
            self.events.add(self.name, "fault", f"{fault}{detail}; `clear {self.name}` (confirmed) to clean_error "
                            "and re-enable")
        if state.warn_code != self._warn_seen:
            self._warn_seen = state.warn_code
            if state.warn_code:
                self.events.add(self.name, "warning", f"warning {state.warn_code}: "
                                f"{self.arm.describe(state.warn_code, 'warning')}")

    def status(self) -> dict[str, Any]:
        state = self.arm.state()
        last = self.last_action
        return {
            "name": self.name, "kind": self.arm.kind, "instruction": self.instruction,
            "halt": self.halt.value, "reason": self.reason, "holding": self.holding, "dry_run": self.safety.dry_run,
            "fault": state.fault, "error_code": state.error_code, "warn_code": state.warn_code,
            "effector": [round(float(v), 4) for v in state.effector],
            "target": [round(float(v), 4) for v in self.target],
            "last_delta": None if last is None else [round(float(v), 4) for v in last.action.delta],
            "ticks": self.stats.ticks, "actions": self.stats.actions_sent, "watchdog": self.stats.watchdog_fires,
            "slow_steps": self.stats.slow_steps, "stale_frames": self.stats.stale_frames,
        }
