"""The simulator as a robot: each world runs in its own process and steps PyBullet in real time,
samples state at ~100 Hz and renders the camera, so a simulated session runs like one on hardware.

Why a process: PyBullet holds the GIL through every call (measured: two worlds on two threads take
twice as long as one), so in-process worlds would serialise every robot and the control threads on
one core. The child owns the PyBullet client; the parent sends setpoints down a pipe and a receiver
thread publishes the state and frames coming up. Frames are released by the child only after the
configured camera latency, like a real camera's, so the runner sees observations as old as in the
data and recordings carry receive times that ingest's latency model turns back into capture times.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import LtdataError
from ..executor.process import start_child
from ..sim import constants as C
from ..sim.state import SimState
from .arm import ArmState
from .cameras import DEFAULT_LATENCY_S, FrameHub
from .timebase import now_ns

MAX_CATCH_UP_S = 0.05  # behind real time by more than this: skip ahead (counted) instead of racing
STATE_PERIOD_NS = 10_000_000  # state messages at 100 Hz
START_TIMEOUT_S = 60.0


@dataclass(frozen=True)
class SimConfig:
    family: str | None = "block2block"  # task drawn at reset: gives a first instruction (None: free play)
    block_set: str = "BLOCK_8"
    control_rate_hz: float = 5.0
    camera_fps: float = 30.0
    camera_latency_s: float = DEFAULT_LATENCY_S
    seed: int | None = None


def _world_main(conn, config: SimConfig) -> None:
    """Child process: build the env, then advance it in real time until told to quit."""
    from ..sim.env import EnvConfig, LanguageTableEnv

    env = LanguageTableEnv(EnvConfig(block_set=config.block_set, control_rate_hz=config.control_rate_hz,
                                     family=config.family, render_mode="fast"))
    env.reset(seed=config.seed)
    conn.send(("ready", env.task, env.instruction, now_ns(), env.state()))
    dt_ns = round(C.TIME_STEP * 1e9)
    frame_ns = round(1e9 / config.camera_fps)
    latency_ns = round(config.camera_latency_s * 1e9)
    delayed: collections.deque = collections.deque()
    t0 = now_ns()
    done = 0
    next_frame = t0
    next_state = t0
    skipped = 0
    while True:
        while conn.poll():
            msg = conn.recv()
            if msg[0] == "quit":
                conn.send(("bye", skipped * dt_ns / 1e9))
                env.close()
                return
            env.set_target(np.asarray(msg[1], float))
            next_state = 0  # report the new target at once
        now = now_ns()
        due = (now - t0) // dt_ns - done
        if due * dt_ns > MAX_CATCH_UP_S * 1e9:
            skip = due - round(MAX_CATCH_UP_S * 1e9 / dt_ns)
            t0 += skip * dt_ns
            skipped += skip
            due -= skip
        for _ in range(int(due)):
            env.substep()
        done += int(due)
        if now >= next_state:
            conn.send(("state", now_ns(), env.state()))
            next_state = now + STATE_PERIOD_NS
        if now >= next_frame:
            delayed.append((env.render_rgb(), now))
            next_frame = max(next_frame + frame_ns, now - frame_ns)
        while delayed and delayed[0][1] + latency_ns <= now_ns():
            rgb, captured = delayed.popleft()
            conn.send(("frame", captured, rgb))
        wake = min(t0 + (done + 1) * dt_ns, next_frame, next_state)
        if delayed:
            wake = min(wake, delayed[0][1] + latency_ns)
        conn.poll(max(0, wake - now_ns()) / 1e9)


class SimWorld:
    """The parent's handle on one simulated world: setpoints down, state and frames up."""

    def __init__(self, name: str, config: SimConfig = SimConfig()):
        self.name = name
        self.config = config
        self.camera = FrameHub(name, config.camera_latency_s)
        self.camera.width, self.camera.height, self.camera.fps = C.IMAGE_WIDTH, C.IMAGE_HEIGHT, config.camera_fps
        self.control_rate_hz = config.control_rate_hz
        self.task: Any = None
        self.instruction = ""
        self._sim_state: SimState | None = None
        self._state: ArmState | None = None
        self._conn = None
        self._proc = None
        self._thread: threading.Thread | None = None
        self._send_lock = threading.Lock()
        self.skipped_s = 0.0  # real time the physics could not keep up with (known at close)

    def start(self) -> None:
        if self._proc is not None:
            return
        self._proc, parent = start_child(_world_main, self.config, name=f"sim-{self.name}")
        self._conn = parent
        if not parent.poll(START_TIMEOUT_S):
            self._proc.kill()
            raise LtdataError(f"simulated robot {self.name}: world did not start within {START_TIMEOUT_S:.0f} s")
        _, self.task, self.instruction, t, state = parent.recv()
        self._set_state(t, state)
        self._thread = threading.Thread(target=self._receive, name=f"sim-rx-{self.name}", daemon=True)
        self._thread.start()

    def _set_state(self, t: int, s: SimState) -> None:
        self._sim_state = s
        self._state = ArmState(t, s.effector_xy, s.target_xy)

    def _receive(self) -> None:
        try:
            while True:
                msg = self._conn.recv()
                if msg[0] == "state":
                    self._set_state(msg[1], msg[2])
                elif msg[0] == "frame":
                    self.camera.publish(msg[2], now_ns(), capture_ns=msg[1])
                elif msg[0] == "bye":
                    self.skipped_s = msg[1]
                    return
        except (EOFError, OSError):
            return

    def set_target(self, xy: np.ndarray) -> None:
        with self._send_lock:
            self._conn.send(("target", np.asarray(xy, float).copy()))

    def state(self) -> ArmState:
        if self._state is None:
            raise LtdataError(f"simulated robot {self.name} is not started")
        return self._state

    def sim_state(self) -> SimState:
        return self._sim_state

    def close(self) -> None:
        if self._proc is None:
            return
        try:
            with self._send_lock:
                self._conn.send(("quit",))
        except (OSError, BrokenPipeError):
            pass
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()
        self._conn.close()
        self._proc = None


class SimEnvView:
    """What the privileged oracle reads of an env (task, state, rate), served from the parent."""

    def __init__(self, world: SimWorld):
        self.world = world
        self.control_rate_hz = world.control_rate_hz

    @property
    def task(self):
        return self.world.task

    def state(self) -> SimState:
        return self.world.sim_state()


class SimArm:
    """The world's arm behind the `Arm` protocol. An e-stop latches until `recover`."""

    kind = "sim"

    def __init__(self, world: SimWorld):
        self.world = world
        self.name = world.name
        self._estopped = False

    def start(self) -> None:
        self.world.start()

    def state(self) -> ArmState:
        s = self.world.state()
        if self._estopped:
            return ArmState(s.time_ns, s.effector, s.target, ready=False)
        return s

    def send_target(self, xy: np.ndarray) -> int:
        if self._estopped:
            return -9  # the SDK's EMERGENCY_STOP code, for symmetry with the xArm
        self.world.set_target(xy)
        return 0

    def hold(self) -> np.ndarray:
        here = self.world.state().effector.copy()
        self.world.set_target(here)
        return here

    def emergency_stop(self) -> None:
        self.hold()
        self._estopped = True

    def recover(self) -> str:
        self._estopped = False
        self.hold()
        return ""

    def describe(self, code: int, kind: str = "error") -> str:
        return "emergency stop" if code == -9 else f"code {code}"

    def close(self) -> None:
        self.world.close()
