"""From command-line specs to a running session: robots, cameras, policies, consoles, recorders.

Robot specs: ``[NAME=]sim`` or ``[NAME=]xarm:IP``. Camera specs, paired with robots in order (one
``sim`` serves every simulated robot): ``sim``, ``realsense[:SERIAL]``, ``realsense-bag:PATH``,
``opencv:N``. Policy specs: a checkpoint directory, ``random``, ``oracle`` (simulated robots only,
privileged), or ``teleop`` (set by `collect`).
"""

from __future__ import annotations

import contextlib
import getpass
import math
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import LtdataError, UsageError
from ..ids import check_id
from ..policy.protocol import Policy, check_rate
from ..sim import constants as C
from .cameras import DEFAULT_LATENCY_S, FrameHub, OpenCVCamera, RealSenseCamera
from .console import Operator, TerminalConsole, WebConsole
from .events import EventLog
from .prompts import prompt_drawer
from .recorder import Recorder, session_extra
from .runner import RobotRunner
from .safety import SafetyConfig
from .session import Session
from .sim_arm import SimArm, SimConfig, SimEnvView, SimWorld
from .teleop import TeleopInput, TeleopPolicy
from .timebase import to_host_ns
from .xarm import XArm, XArmConfig


@dataclass
class RunSpec:
    robots: list[str]
    cameras: list[str] = field(default_factory=lambda: ["sim"])
    policy: str = "random"
    rate_hz: float | None = None  # None: the policy's own rate (5 Hz for built-ins)
    instruction: str = ""  # "" = the simulator task's instruction, else nothing until the operator types
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    camera_latency_s: float = DEFAULT_LATENCY_S
    family: str | None = "block2block"
    seed: int | None = None
    xarm: dict[str, Any] = field(default_factory=dict)  # XArmConfig overrides (z_mm, speed_mm_s, ...)
    device: str = "cpu"
    teleop_speed_m_s: float = 0.1

    def validate(self) -> RunSpec:
        """Refuse numbers that cannot work before anything starts (SafetyConfig checks its own)."""
        rules = {"above 0": lambda v: v > 0, ">= 0": lambda v: v >= 0, "": lambda v: True}
        for what, value, rule in (("--rate (Hz)", self.rate_hz, "above 0"),
                                  ("teleop --speed (m/s)", self.teleop_speed_m_s, "above 0"),
                                  ("xArm --speed (mm/s)", self.xarm.get("speed_mm_s"), "above 0"),
                                  ("--camera-latency (s)", self.camera_latency_s, ">= 0"),
                                  ("xArm --z-mm", self.xarm.get("z_mm"), "")):
            if value is not None and not (math.isfinite(value) and rules[rule](value)):
                raise UsageError(f"{what} must be a finite number {rule}".rstrip() + f", got {value!r}")
        return self


@dataclass
class Robot:
    """One robot's parts before it runs."""

    name: str
    arm: Any
    camera: FrameHub
    env_view: SimEnvView | None  # what the oracle reads (simulated robots)
    first_instruction: str


def parse_robot(spec: str, index: int) -> tuple[str, str, str]:
    name, _, body = spec.rpartition("=")
    kind, _, arg = body.partition(":")
    if kind not in ("sim", "xarm"):
        raise LtdataError(f"--robot {spec!r}: expected [NAME=]sim or [NAME=]xarm:IP")
    if kind == "xarm" and not arg:
        raise LtdataError(f"--robot {spec!r}: xarm needs an address, e.g. xarm:192.168.1.221")
    name = name or (f"{kind}{index}" if kind == "sim" else f"xarm-{arg}")
    return check_id(name, f"--robot {spec!r}: robot name"), kind, arg  # it names recorded episodes


def _camera(spec: str, name: str, latency_s: float) -> FrameHub:
    kind, _, arg = spec.partition(":")
    if kind == "realsense":
        return RealSenseCamera(name, serial=arg, latency_s=latency_s)
    if kind == "realsense-bag":
        return RealSenseCamera(name, bag=arg, latency_s=latency_s)
    if kind == "opencv":
        if not arg.isdigit():
            raise LtdataError(f"--camera {spec!r}: expected opencv:N (a device index)")
        return OpenCVCamera(name, int(arg), latency_s=latency_s)
    raise LtdataError(f"--camera {spec!r}: expected sim, realsense[:SERIAL], realsense-bag:PATH or opencv:N")


def policy_rate(spec: RunSpec) -> float:
    """The control rate of the run: the checkpoint's, else --rate, else the paper's 5 Hz."""
    if spec.policy not in ("random", "oracle", "teleop"):
        from ..policy.checkpoint import read_meta

        path = Path(spec.policy)
        if not path.exists():
            raise LtdataError(f"policy {spec.policy!r} is neither random, oracle nor an existing checkpoint")
        rate = read_meta(path).control_rate_hz
        if spec.rate_hz is not None and abs(spec.rate_hz - rate) > 1e-6:
            raise LtdataError(f"--rate {spec.rate_hz:g} Hz but the checkpoint was trained at {rate:g} Hz; "
                              "a delta action at another rate moves at another speed")
        return rate
    return spec.rate_hz or 5.0


def build_robots(spec: RunSpec, rate_hz: float) -> list[Robot]:
    parsed = [parse_robot(s, i) for i, s in enumerate(spec.robots)]
    cams = list(spec.cameras)
    if len(cams) == 1 and len(parsed) > 1:
        if cams[0] != "sim":
            raise LtdataError("several robots need one --camera each (in --robot order); only `sim` is shared")
        cams = cams * len(parsed)
    if len(cams) != len(parsed):
        raise LtdataError(f"{len(parsed)} --robot but {len(cams)} --camera: give one camera per robot")
    robots = []
    for (name, kind, arg), cam in zip(parsed, cams):
        if kind == "sim":
            if cam != "sim":
                raise LtdataError(f"robot {name}: a simulated robot films with --camera sim")
            if rate_hz not in C.SUBSTEPS:
                raise LtdataError(f"the simulator runs at {sorted(C.SUBSTEPS)} Hz, not {rate_hz:g}")
            world = SimWorld(name, SimConfig(family=spec.family, control_rate_hz=rate_hz,
                                             camera_latency_s=spec.camera_latency_s, seed=spec.seed))
            robots.append(Robot(name, SimArm(world), world.camera, SimEnvView(world), spec.instruction))
        else:
            if cam == "sim":
                raise LtdataError(f"robot {name}: a real arm needs a real camera (realsense or opencv:N)")
            arm = XArm(name, XArmConfig(ip=arg, **spec.xarm))
            robots.append(Robot(name, arm, _camera(cam, name, spec.camera_latency_s), None, spec.instruction))
    return robots


def make_policy(spec: RunSpec, robot: Robot, rate_hz: float, teleop: TeleopInput | None) -> Policy:
    if spec.policy == "teleop":
        return TeleopPolicy(teleop, robot.name, rate_hz, spec.teleop_speed_m_s)
    if spec.policy == "random":
        from ..policy.baselines import RandomPolicy

        return RandomPolicy(rate_hz, C.ACTION_LIMIT, (C.IMAGE_HEIGHT, C.IMAGE_WIDTH), seed=spec.seed)
    if spec.policy == "oracle":
        if robot.env_view is None:
            raise LtdataError("the oracle reads the simulator's true state: simulated robots only")
        from ..sim.oracle import OraclePolicy

        return OraclePolicy(robot.env_view)
    from ..policy.checkpoint import load_policy

    policy = load_policy(spec.policy, device=spec.device)
    check_rate(policy, rate_hz, "runner")
    return policy


@dataclass
class SessionResult:
    session_id: str
    stats: dict[str, Any]  # robot -> RobotStats
    episodes: list[Path]
    events: EventLog
    timeline: list
    capture_ns: dict[str, list[int]]  # robot -> host capture time of every recorded frame


class _Live:
    """A session's parts from start to close, in the order they come up and go down."""

    def __init__(self, spec: RunSpec, rate: float, robots: list[Robot], log_dir: Path | None,
                 teleop: TeleopInput | None, prompts: bool):
        self.spec, self.robots = spec, robots
        self.events = EventLog(log_dir / "events.jsonl" if log_dir else None)
        self._cameras("start")
        # Simulated robots' first instruction is the task's, known once the world starts.
        self.runners = [RobotRunner(r.name, r.arm, r.camera, make_policy(spec, r, rate, teleop), self.events,
                                    spec.safety, r.first_instruction) for r in robots]
        self.session = Session(self.runners, self.events, log_dir / "timeline.jsonl" if log_dir else None)
        self.operator = Operator(self.session, prompt_drawer(spec.seed) if prompts else None, teleop, spec.policy)
        self.web: WebConsole | None = None
        self.recorders: list[Recorder] = []

    def _cameras(self, verb: str) -> None:
        for cam in {id(r.camera): r.camera for r in self.robots}.values():  # one sim camera may serve several
            if hasattr(cam, verb):
                getattr(cam, verb)()

    def start(self) -> None:
        self.session.start()
        for r, robot in zip(self.runners, self.robots):
            if not r.instruction and robot.env_view is not None and robot.env_view.world.instruction:
                self.session.instruct(robot.env_view.world.instruction, r.name, source="sim-task")

    def record(self, record_dir: Path, session_id: str, operator_name: str) -> None:
        shown = [self.operator.new_prompt()] if self.operator.draw_prompt is not None else []
        who = operator_name or getpass.getuser()
        self.recorders = [Recorder(record_dir, r, f"{session_id}-{r.name}", operator=who, prompts=shown)
                          for r in self.runners]
        for rec in self.recorders:
            rec.start()
        self.operator.record(self.recorders)

    def open_consoles(self, server: Any, terminal: bool, say: Callable[[str], None]) -> None:
        if server is not None:
            self.web = WebConsole(self.operator, server)
            self.web.start()
            say(f"web console (open this URL, it carries the session token): {self.web.url}")
        if terminal:
            TerminalConsole(self.operator).start()

    def wait(self, duration_s: float | None, say: Callable[[str], None]) -> None:
        """Until the operator quits or `duration_s` passes; Ctrl-C is the keyboard e-stop."""
        deadline = None if duration_s is None else time.monotonic() + duration_s
        try:
            while not self.operator.quit.wait(0.1):
                if deadline is not None and time.monotonic() >= deadline:
                    break
        except KeyboardInterrupt:
            say(f"keyboard e-stop: {self.session.emergency_stop('keyboard').message()}")

    def finish_recording(self, session_id: str) -> tuple[list[Path], dict[str, list[int]]]:
        """Stop every recorded arm, then write each episode (with the prompts shown and the session's facts)."""
        episodes, captures = [], {}
        for rec in self.recorders:
            rec.runner.stop_motion("session ends")
        for rec in self.recorders:
            rec.writer.meta["prompts"] = list(self.operator.prompts)
            episodes.append(rec.close(session_extra(rec.runner, self.session.timeline, self.spec.policy, session_id)))
            captures[rec.runner.name] = [to_host_ns(t) for t in rec.capture_ns]
        self.recorders = []
        self.operator.record([])
        return episodes, captures

    def close(self) -> None:
        """Whatever happened: unfinished recordings are aborted, then consoles, arms and cameras stop."""
        for rec in self.recorders:
            rec.abort()
        if self.web is not None:
            self.web.close()
        self.session.close()
        self._cameras("stop")
        self.events.close()


def run_session(spec: RunSpec, *, record_dir: Path | None = None, operator_name: str = "", web_port: int | None = 8765,
                terminal: bool = True, duration_s: float | None = None, log_dir: Path | None = None,
                teleop: TeleopInput | None = None, prompts: bool = False, say: Callable[[str], None] = print,
                on_started: Callable[[Session, Operator, WebConsole | None], None] | None = None) -> SessionResult:
    """Run until the operator quits, `duration_s` passes or Ctrl-C (the keyboard e-stop).

    The web console's port is bound first: a busy port is an error before any camera or robot starts."""
    session_id = time.strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]
    spec.validate()
    rate = policy_rate(spec)
    spec.safety.step_m(rate)
    with WebConsole.bind(web_port) if web_port is not None else contextlib.nullcontext() as server:
        robots = build_robots(spec, rate)
        live = _Live(spec, rate, robots, log_dir or (record_dir / ".sessions" / session_id if record_dir else None),
                     teleop, prompts)
        episodes, captures = [], {}
        try:
            live.start()
            if record_dir is not None:
                live.record(record_dir, session_id, operator_name)
            live.open_consoles(server, terminal, say)
            if on_started is not None:
                on_started(live.session, live.operator, live.web)
            live.wait(duration_s, say)
            episodes, captures = live.finish_recording(session_id)
        finally:
            live.close()
        return SessionResult(session_id, {r.name: r.stats for r in live.runners}, episodes, live.events,
                             list(live.session.timeline), captures)
