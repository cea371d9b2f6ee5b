"""The Language-Table Gymnasium environment (PyBullet, headless).

Physics as the public reference: 240 Hz, 24 substeps per 10 Hz control step (48 at 5 Hz), IK once
per control step to link 6 at a fixed height, pointing down, position control. An action is a
delta on the commanded target, clipped to the workspace.

Besides `reset`/`step`, callers that record at physics rate (the sim collector) use `command` +
`substep` (or `step(action, on_substep=...)`), `state()` and `render_rgb()` at any moment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import pybullet as p

from ..errors import LtdataError
from ..schema import EFFECTOR, EFFECTOR_TARGET, INSTRUCTION_LENGTH, SIM_INSTRUCTION, SIM_RGB
from ..workspace import RESET_X, RESET_Y, TARGET_X, TARGET_Y
from . import constants as C
from .blocks import create_block
from .instructions import encode_instruction
from .render import RENDER_MODES, make_renderer
from .scene import add_static_scene
from .state import SimState
from .tasks import ALL_FAMILIES, Condition, Task, sample_task

LOW = np.array([TARGET_X[0], TARGET_Y[0]])
HIGH = np.array([TARGET_X[1], TARGET_Y[1]])


@dataclass(frozen=True)
class EnvConfig:
    """What an environment is: blocks, rate, task family and how (whether) it renders."""

    block_set: str = "BLOCK_8"  # a name in constants.BLOCK_SETS or RANDOM_<k> (k of the 16 sim blocks)
    control_rate_hz: float = C.DEFAULT_CONTROL_RATE_HZ
    family: str | None = "block2block"  # task family drawn at reset (None: no task, free play)
    render_mode: str = "fast"  # "fast" | "reference" (TinyRenderer on the whole scene) | "none"

    def validate(self) -> EnvConfig:
        if self.control_rate_hz not in C.SUBSTEPS:
            raise LtdataError(f"control rate {self.control_rate_hz:g} Hz unsupported; choose {sorted(C.SUBSTEPS)}")
        if self.family is not None and self.family not in ALL_FAMILIES:
            raise LtdataError(f"unknown task family {self.family!r}; choose from {', '.join(ALL_FAMILIES)}")
        if self.render_mode not in RENDER_MODES:
            raise LtdataError(f"unknown render mode {self.render_mode!r}; choose from {', '.join(RENDER_MODES)}")
        block_pool(self.block_set)
        return self


def block_pool(block_set: str) -> tuple[tuple[str, ...], int]:
    """All blocks the set can use and how many are in play per episode."""
    if block_set in C.BLOCK_SETS:
        blocks = C.BLOCK_SETS[block_set]
        return blocks, len(blocks)
    if block_set.startswith(C.RANDOM_SET_PREFIX):
        k = block_set[len(C.RANDOM_SET_PREFIX):]
        if k.isdigit() and 1 <= int(k) <= len(C.BLOCKS_16):
            return C.BLOCKS_16, int(k)
    raise LtdataError(f"unknown block set {block_set!r}; choose from {', '.join(C.BLOCK_SETS)} or RANDOM_<1..16>")


class LanguageTableEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: EnvConfig = EnvConfig()):
        self.config = config.validate()
        self.control_rate_hz = config.control_rate_hz
        self.substeps_per_step = C.SUBSTEPS[config.control_rate_hz]
        self.render_mode = "rgb_array"
        h, w = C.IMAGE_HEIGHT, C.IMAGE_WIDTH
        self.observation_space = gym.spaces.Dict({
            SIM_RGB: gym.spaces.Box(0, 255, (h, w, 3), np.uint8),
            EFFECTOR.sim: gym.spaces.Box(-np.inf, np.inf, (2,), np.float32),
            EFFECTOR_TARGET.sim: gym.spaces.Box(-np.inf, np.inf, (2,), np.float32),
            SIM_INSTRUCTION: gym.spaces.Box(0, 255, (INSTRUCTION_LENGTH,), np.int32),
        })
        self.action_space = gym.spaces.Box(-C.ACTION_LIMIT, C.ACTION_LIMIT, (2,), np.float32)
        self._client = p.connect(p.DIRECT)
        self._build_world()
        self._pool, self._n_play = block_pool(config.block_set)
        self._in_play: tuple[str, ...] = self._pool[: self._n_play]
        self._renderer = make_renderer(config.render_mode, self._client, self._scene(), (h, w))
        self.rgb_observations = config.render_mode != "none"  # whether observations carry `rgb`
        self._video_renderer = None
        self._sized_renderers: dict[tuple[int, int], Any] = {}
        self._target = np.array([np.mean(RESET_X), 0.0])
        self._time_s = 0.0
        self.task: Task | None = None
        self.instruction = ""
        self._rng = np.random.default_rng()

    # --- world -------------------------------------------------------------------------------
    def _build_world(self) -> None:
        cid = self._client
        p.setGravity(0, 0, C.GRAVITY, physicsClientId=cid)
        p.setTimeStep(C.TIME_STEP, physicsClientId=cid)
        self._plane, self._board = add_static_scene(cid)
        self._arm = p.loadURDF(C.ARM_URDF, [0, 0, 0], useFixedBase=True, physicsClientId=cid)
        self._joints = list(range(1, C.ARM_JOINTS + 1))  # joint 0 fixes link_base to the world
        self._down = p.getQuaternionFromEuler(C.EFFECTOR_DOWN_EULER)
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=C.EFFECTOR_RADIUS, height=C.EFFECTOR_LENGTH, physicsClientId=cid)
        vis = p.createVisualShape(p.GEOM_CYLINDER, radius=C.EFFECTOR_RADIUS, length=C.EFFECTOR_LENGTH,
                                  rgbaColor=C.EFFECTOR_RGBA, physicsClientId=cid)
        self._effector = p.createMultiBody(0.01, col, vis, basePosition=[0.35, 0, C.EFFECTOR_HEIGHT - C.EFFECTOR_LENGTH / 2],
                                           physicsClientId=cid)
        p.changeDynamics(self._effector, -1, lateralFriction=C.EFFECTOR_FRICTION, physicsClientId=cid)
        # Link 6 points down, so its +z runs towards the board: the cylinder hangs below it.
        self._effector_joint = p.createConstraint(self._arm, C.ARM_TIP_LINK, self._effector, -1, p.JOINT_FIXED, [0, 0, 0],
                                                  [0, 0, C.EFFECTOR_LENGTH / 2], [0, 0, 0], physicsClientId=cid)
        p.changeConstraint(self._effector_joint, maxForce=1e4, physicsClientId=cid)
        pool, _ = block_pool(self.config.block_set)
        self._block_ids = {b: create_block(p, cid, b) for b in pool}

    def _scene(self) -> dict[str, Any]:
        return {"arm": self._arm, "effector": self._effector, "blocks": self._block_ids}

    def close(self) -> None:
        if self._client is not None:
            if self._renderer is not None:
                self._renderer.close()
            if self._video_renderer is not None:
                self._video_renderer.close()
            for r in self._sized_renderers.values():
                r.close()
            p.disconnect(self._client)
            self._client = None

    # --- arm control ---------------------------------------------------------------------------
    def _ik(self, xy: np.ndarray, iterations: int = 20) -> list[float]:
        return list(p.calculateInverseKinematics(self._arm, C.ARM_TIP_LINK, [float(xy[0]), float(xy[1]), C.EFFECTOR_HEIGHT],
                                                 self._down, maxNumIterations=iterations, physicsClientId=self._client))[: C.ARM_JOINTS]

    def _place_arm(self, xy: np.ndarray) -> None:
        for _ in range(4):  # a few IK rounds from the reset pose converge tightly
            q = self._ik(xy, 100)
            for j, v in zip(self._joints, q):
                p.resetJointState(self._arm, j, v, physicsClientId=self._client)
        pos, orn = p.getLinkState(self._arm, C.ARM_TIP_LINK, computeForwardKinematics=True, physicsClientId=self._client)[4:6]
        eff = p.multiplyTransforms(pos, orn, [0, 0, C.EFFECTOR_LENGTH / 2], [0, 0, 0, 1])
        p.resetBasePositionAndOrientation(self._effector, eff[0], eff[1], physicsClientId=self._client)

    def command(self, action: np.ndarray) -> np.ndarray:
        """Apply one control action: move the commanded target (clipped) and run IK once."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -C.ACTION_LIMIT, C.ACTION_LIMIT)
        self.set_target(self._target + a)
        return self._target.copy()

    def set_target(self, xy: np.ndarray) -> None:
        self._target = np.clip(np.asarray(xy, dtype=np.float64).reshape(2), LOW, HIGH)
        p.setJointMotorControlArray(self._arm, self._joints, p.POSITION_CONTROL, targetPositions=self._ik(self._target),
                                    forces=[C.JOINT_FORCE] * C.ARM_JOINTS, physicsClientId=self._client)

    def substep(self) -> None:
        """Advance physics by one 1/240 s substep."""
        p.stepSimulation(physicsClientId=self._client)
        self._time_s += C.TIME_STEP

    # --- gym API -------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        family = options.get("family", self.config.family)
        condition: Condition | None = options.get("condition")
        if condition is not None:
            family = condition.family
        self._restore()
        self.task = None
        for _ in range(C.MAX_RESET_TRIES):
            self._sample_layout()
            # Judge the layout before settling (cheap), then fix the task on the settled state.
            if family is None or sample_task(self._rng, family, self.state(), condition) is not None:
                for _ in range(C.SETTLE_SUBSTEPS):
                    self.substep()
                self._time_s = 0.0
                if family is None:
                    break
                self.task = sample_task(self._rng, family, self.state(), condition)
                if self.task is not None:
                    break
        else:
            raise LtdataError(f"no layout of {self.config.block_set} hosts {condition.label() if condition else family} "
                              f"after {C.MAX_RESET_TRIES} tries")
        self.instruction = self.task.instruction if self.task else options.get("instruction", "")
        return self.observation(), self._info()

    def _restore(self) -> None:
        """A freshly built world, so an episode never depends on the ones before (restoreState
        leaves solver warm-start state behind: trajectories drifted by ~5e-5 m)."""
        p.resetSimulation(physicsClientId=self._client)
        self._build_world()

    def _sample_layout(self) -> None:
        rng = self._rng
        if self._n_play < len(self._pool):
            idx = np.sort(rng.choice(len(self._pool), self._n_play, replace=False))
            self._in_play = tuple(self._pool[i] for i in idx)
        lo, hi = np.array([RESET_X[0], RESET_Y[0]]), np.array([RESET_X[1], RESET_Y[1]])
        effector = rng.uniform(lo, hi)
        placed: list[np.ndarray] = []
        for _ in range(C.MAX_RESET_TRIES):
            placed = []
            for _ in range(self._n_play):
                for _ in range(C.MAX_RESET_TRIES):
                    xy = rng.uniform(lo, hi)
                    if np.hypot(*(xy - effector)) > C.MIN_EFFECTOR_CLEARANCE and all(
                            np.hypot(*(xy - q)) > C.MIN_BLOCK_CENTRE_DISTANCE for q in placed):
                        placed.append(xy)
                        break
                else:
                    break
            if len(placed) == self._n_play:
                break
        else:
            raise LtdataError(f"could not place {self._n_play} blocks in the reset box")
        yaws = rng.uniform(-math.pi, math.pi, self._n_play)
        park = 0
        for b, body in self._block_ids.items():
            if b in self._in_play:
                k = self._in_play.index(b)
                pos = [*placed[k], C.BLOCK_HEIGHT / 2]
                orn = p.getQuaternionFromEuler([0, 0, float(yaws[k])])
            else:
                pos, orn = [C.PARK_XY[0] + 0.1 * park, C.PARK_XY[1], C.BLOCK_HEIGHT / 2], [0, 0, 0, 1]
                park += 1
            p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=self._client)
        self._place_arm(effector)
        self.set_target(effector)

    def step(self, action: np.ndarray, on_substep: Callable[[LanguageTableEnv], None] | None = None):
        """One control step; `on_substep(env)` runs after every physics substep (e.g. to log at 100+ Hz)."""
        self.command(action)
        for _ in range(self.substeps_per_step):
            self.substep()
            if on_substep is not None:
                on_substep(self)
        success = bool(self.task.success(self.state())) if self.task else False
        return self.observation(), float(success), success, False, self._info(success)

    def _info(self, success: bool = False) -> dict[str, Any]:
        return {"instruction": self.instruction, "success": success,
                "family": self.task.family if self.task else None,
                "condition": self.task.condition if self.task else None}

    # --- observations and state ----------------------------------------------------------------
    def set_instruction(self, text: str) -> None:
        encode_instruction(text)  # refuse what the observation cannot carry
        self.instruction = text

    @property
    def time_s(self) -> float:
        return self._time_s

    @property
    def blocks(self) -> tuple[str, ...]:
        return self._in_play

    def state(self) -> SimState:
        cid = self._client
        xy, yaw = [], []
        for b in self._in_play:
            pos, orn = p.getBasePositionAndOrientation(self._block_ids[b], physicsClientId=cid)
            xy.append(pos[:2])
            yaw.append(p.getEulerFromQuaternion(orn)[2])
        eff = p.getBasePositionAndOrientation(self._effector, physicsClientId=cid)[0]
        return SimState(self._in_play, np.array(xy, float), np.array(yaw, float), np.array(eff[:2], float),
                        self._target.copy(), self._time_s)

    def observation(self) -> dict[str, np.ndarray]:
        eff = p.getBasePositionAndOrientation(self._effector, physicsClientId=self._client)[0]
        obs = {
            EFFECTOR.sim: np.array(eff[:2], np.float32),
            EFFECTOR_TARGET.sim: self._target.astype(np.float32),
            SIM_INSTRUCTION: encode_instruction(self.instruction),
        }
        if self.rgb_observations:
            obs[SIM_RGB] = self.render_rgb()
        return obs

    def render_rgb(self, size: tuple[int, int] | None = None) -> np.ndarray:
        """The (180, 320, 3) uint8 camera image of the current state; `size` (h, w) for another
        resolution of the same camera (e.g. the real camera's 360x640), rendered natively."""
        if size is not None and tuple(size) != (C.IMAGE_HEIGHT, C.IMAGE_WIDTH):
            if tuple(size) not in self._sized_renderers:
                self._sized_renderers[tuple(size)] = make_renderer("fast", self._client, self._scene(), tuple(size))
            return self._sized_renderers[tuple(size)].render()
        if self._renderer is None:
            self._renderer = make_renderer("fast", self._client, self._scene(), (C.IMAGE_HEIGHT, C.IMAGE_WIDTH))
        return self._renderer.render()

    def joint_positions(self) -> np.ndarray:
        """The arm's measured joint angles (radians), joints 1..ARM_JOINTS."""
        return np.array([st[0] for st in p.getJointStates(self._arm, self._joints, physicsClientId=self._client)], float)

    def render(self) -> np.ndarray:
        """A larger frame for videos with the instruction written on it."""
        from .render import annotate

        if self._video_renderer is None:
            size = (C.IMAGE_HEIGHT * C.VIDEO_SCALE, C.IMAGE_WIDTH * C.VIDEO_SCALE)
            self._video_renderer = make_renderer("fast", self._client, self._scene(), size)
        success = bool(self.task.success(self.state())) if self.task else False
        return annotate(self._video_renderer.render(), self.instruction, success)


def make_env(**kwargs: Any) -> LanguageTableEnv:
    return LanguageTableEnv(replace(EnvConfig(), **kwargs))
