"""UFACTORY xArm behind the `Arm` protocol, on the official SDK (`pip install xarm-python-sdk`).

Streaming mode: **mode 7, Cartesian online trajectory planning**, with `set_position(..., wait=False)`.
Each 5 Hz setpoint replaces the running target and the controller plans to it within its speed and
acceleration limits, so motion is smooth between sparse setpoints and the arm stops by itself at
the last one if setpoints stop. The alternatives were weighed: mode 1 (servo, `set_servo_cartesian`)
executes each pose at once at full speed and wants a ~100 Hz stream, so 5 Hz deltas would jerk;
mode 5 (Cartesian velocity with a duration watchdog) fits velocity commands, but our actions are
position deltas and converting them adds a second integrator that drifts from the commanded target.
Mode 7 needs a firmware that has it (the SDK documents modes 6 and 7 as online planning).

The effector moves in the plane of the data: fixed height and a tool pointing down, xy in metres in
the robot base frame (plus an optional board offset), clamped by the runner's safety gate to the
workspace in ltdata/workspace.py before anything is sent. Errors and warnings are read from the
SDK's report every poll and surfaced with their SDK descriptions; `recover` (clean_error, clean_warn,
motion_enable, set_mode, set_state) runs only when the operator confirms.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import LtdataError
from .arm import ArmState
from .timebase import now_ns, sleep_until

STREAM_MODE = 7  # Cartesian online trajectory planning
READY_STATES = (1, 2)  # 1 in motion, 2 sleeping (idle, accepting motion); 3 paused, 4 stopped
API_CODES = {-1: "not connected", -2: "not ready (errors, not enabled or wrong state)", -6: "Cartesian limit",
             -7: "joint limit", -8: "out of range", -9: "emergency stop", 1: "controller has an uncleared error",
             2: "controller has an uncleared warning", 3: "reply timeout", 9: "state not ready to move"}


@dataclass(frozen=True)
class XArmConfig:
    ip: str
    z_mm: float = 145.0  # height of the plane the effector moves in (calibrate per setup)
    roll_deg: float = 180.0  # tool pointing down
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0
    speed_mm_s: float = 250.0  # planner limits in mode 7 (a 0.05 m step per 0.2 s tick is 250 mm/s)
    acc_mm_s2: float = 2500.0
    offset_mm: tuple[float, float] = (0.0, 0.0)  # board frame -> robot base frame, added to every xy
    poll_hz: float = 100.0  # state reports sampled this often (and logged by the recorder)


class XArm:
    """One xArm. `api_factory(ip)` builds the SDK object (the tests pass a fake of `XArmAPI`)."""

    kind = "xarm"

    def __init__(self, name: str, config: XArmConfig, api_factory: Callable[[str], Any] | None = None):
        self.name = name
        self.config = config
        self._factory = api_factory or _sdk_factory
        self.api: Any = None
        self._target = np.zeros(2)
        self._state: ArmState | None = None
        self._estopped = False
        self._stop = threading.Event()
        self._poller: threading.Thread | None = None
        self._lock = threading.Lock()  # one SDK command at a time

    # --- units ------------------------------------------------------------------------------------
    def _to_mm(self, xy: np.ndarray) -> tuple[float, float]:
        return float(xy[0]) * 1000.0 + self.config.offset_mm[0], float(xy[1]) * 1000.0 + self.config.offset_mm[1]

    def _to_m(self, x_mm: float, y_mm: float) -> np.ndarray:
        return np.array([(x_mm - self.config.offset_mm[0]) / 1000.0, (y_mm - self.config.offset_mm[1]) / 1000.0])

    # --- lifecycle --------------------------------------------------------------------------------
    def start(self) -> None:
        self.api = self._factory(self.config.ip)
        code = self.api.connect()
        if not self.api.connected:
            raise LtdataError(f"xArm {self.name} at {self.config.ip}: cannot connect (code {code})")
        if self.api.error_code == 0:
            self._enable()
        self._poll()
        self._target = self._state.effector.copy()
        self._poller = threading.Thread(target=self._poll_loop, name=f"xarm-{self.name}", daemon=True)
        self._poller.start()

    def _enable(self) -> int:
        with self._lock:
            for call in (lambda: self.api.motion_enable(enable=True), lambda: self.api.set_mode(STREAM_MODE),
                         lambda: self.api.set_state(0)):
                code = call()
                if code != 0:
                    return code
        return 0

    def _poll(self) -> None:
        api = self.api
        pos = api.position
        connected = bool(api.connected)
        ready = connected and not self._estopped and api.mode == STREAM_MODE and api.state in READY_STATES
        self._state = ArmState(now_ns(), self._to_m(pos[0], pos[1]), self._target.copy(), int(api.error_code or 0),
                               int(api.warn_code or 0), connected, ready)

    def _poll_loop(self) -> None:
        period = round(1e9 / self.config.poll_hz)
        due = now_ns()
        while not self._stop.is_set():
            self._poll()
            due = max(due + period, now_ns())
            sleep_until(due)

    def state(self) -> ArmState:
        if self._state is None:
            raise LtdataError(f"xArm {self.name} is not started")
        return self._state

    # --- commands ---------------------------------------------------------------------------------
    def _move(self, x_mm: float, y_mm: float) -> int:
        c = self.config
        with self._lock:
            if self._estopped:  # checked under the lock: no setpoint can follow an e-stop
                return -9
            return self.api.set_position(x=x_mm, y=y_mm, z=c.z_mm, roll=c.roll_deg, pitch=c.pitch_deg, yaw=c.yaw_deg,
                                         speed=c.speed_mm_s, mvacc=c.acc_mm_s2, is_radian=False, wait=False)

    def send_target(self, xy: np.ndarray) -> int:
        code = self._move(*self._to_mm(xy))
        if code == 0:
            self._target = np.asarray(xy, float).copy()
        return code

    def hold(self) -> np.ndarray:
        """Replace the running target with the pose the arm has now: the planner decelerates to it."""
        pos = self.api.position
        here = self._to_m(pos[0], pos[1])
        if not self._estopped and self.api.connected and self.api.error_code == 0:
            self._move(pos[0], pos[1])
        self._target = here
        return here.copy()

    def emergency_stop(self) -> None:
        self._estopped = True
        with self._lock:
            self.api.emergency_stop()
        self._poll()

    def recover(self) -> str:
        """clean_error + clean_warn, then enable, mode 7, state 0; reconnects first when disconnected."""
        api = self.api
        if not api.connected:
            api.connect()
            if not api.connected:
                return "still disconnected"
        with self._lock:
            api.clean_error()
            api.clean_warn()
        code = self._enable()
        self._poll()
        if api.error_code:
            return f"error {api.error_code} persists: {self.describe(api.error_code)}"
        if code != 0:
            return f"re-enable failed: {self.describe(code, 'api')}"
        self._estopped = False
        self._poll()
        self._target = self._state.effector.copy()
        return ""

    def describe(self, code: int, kind: str = "error") -> str:
        """A controller error/warning code in the SDK's words, or an API return code ("api")."""
        if kind == "api":
            return f"{API_CODES.get(code, 'failed')} (API code {code})"
        from ..extras import require_extra

        codes = require_extra("xarm.core.config.x_code", "robot", "the xArm's error and warning texts")
        info = (codes.ControllerWarn if kind == "warning" else codes.ControllerError)(code)
        return f"{info.title['en']} ({'W' if kind == 'warning' else 'C'}{code}). {info.description['en']}".strip()

    def close(self) -> None:
        self._stop.set()
        if self._poller is not None:
            self._poller.join(timeout=2.0)
        if self.api is not None and self.api.connected:
            self.hold()
            self.api.disconnect()


def _sdk_factory(ip: str) -> Any:
    from ..extras import require_extra

    XArmAPI = require_extra("xarm.wrapper", "robot", "--robot xarm:IP").XArmAPI
    return XArmAPI(ip, is_radian=False, do_not_open=True)
