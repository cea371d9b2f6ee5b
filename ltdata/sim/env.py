"""The Language-Table Gymnasium environment (PyBullet, headless), built to match the public
environment (google-research/language-table; `benchmarks/sim_parity.py` measures how closely).

Physics as the public env: 240 Hz, 24 substeps per 10 Hz control step (48 at 5 Hz); the commanded
target moves by the action, is clipped to the board, and IK (100 iterations, rest poses and joint
ranges) runs once per control step for link 6 at a fixed height, pointing down, under position
control. Resets follow the public sequence: a fresh world, blocks away while it settles, the arm
driven to a random start, blocks dropped at random poses (> 0.0175 m apart, > 0.06 m from the
target) and settled by physics, then a task drawn as the public rewards draw it; a layout that
cannot host one is drawn again.

Modes: "parity" (default) pays 100 on success and does not clip actions (only the target is
clipped), as the public env; "ltdata" pays 1.0 and clips actions to the action space. Instructions
come from the public grammar ("parity") or ours ("ltdata"), by default the mode's own.

Besides `reset`/`step`, callers that record at physics rate (the sim collector) use `command` +
`substep` (or `step(action, on_substep=...)`), `state()` and `render_rgb()` at any moment;
`layout()` captures a world that `reset(options={"layout": ...})` puts back.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np

from ..errors import LtdataError
from ..extras import pybullet as p  # quiet: no build banner
from ..schema import EFFECTOR, EFFECTOR_TARGET, INSTRUCTION_LENGTH, SIM_INSTRUCTION, SIM_RGB
from ..workspace import RESET_X, RESET_Y, TARGET_X, TARGET_Y
from . import constants as C
from .blocks import create_block
from .instructions import STYLES, encode_instruction, generate
from .render import RENDER_MODES, make_renderer
from .scene import add_effector, add_static_scene
from .state import Layout, SimState
from .tasks import ALL_FAMILIES, Condition, Task, bind_task, neighbours, sample_task

LOW = np.array([TARGET_X[0], TARGET_Y[0]])
HIGH = np.array([TARGET_X[1], TARGET_Y[1]])


@dataclass(frozen=True)
class EnvConfig:
    """What an environment is: blocks, rate, task family, how (whether) it renders, and its mode."""

    block_set: str = "BLOCK_8"  # a name in constants.BLOCK_SETS or RANDOM_<k> (k of the 16 sim blocks)
    control_rate_hz: float = C.DEFAULT_CONTROL_RATE_HZ
    family: str | None = "block2block"  # task family drawn at reset (None: no task, free play)
    render_mode: str = "fast"  # "fast" | "reference" (TinyRenderer on the whole scene) | "none"
    mode: str = "parity"  # "parity" (as the public env) | "ltdata" (reward 1, actions clipped)
    instructions: str | None = None  # "parity" | "ltdata" grammar; None: the mode's own
    delay_reward_steps: int = 0  # success counts once the goal has held this many earlier steps

    @property
    def style(self) -> str:
        return self.instructions or self.mode

    def validate(self) -> EnvConfig:
        if self.control_rate_hz not in C.SUBSTEPS:
            raise LtdataError(f"control rate {self.control_rate_hz:g} Hz unsupported; choose {sorted(C.SUBSTEPS)}")
        if self.family is not None and self.family not in ALL_FAMILIES:
            raise LtdataError(f"unknown task family {self.family!r}; choose from {', '.join(ALL_FAMILIES)}")
        if self.render_mode not in RENDER_MODES:
            raise LtdataError(f"unknown render mode {self.render_mode!r}; choose from {', '.join(RENDER_MODES)}")
        if self.mode not in C.ENV_MODES:
            raise LtdataError(f"unknown env mode {self.mode!r}; choose from {', '.join(C.ENV_MODES)}")
        if self.style not in STYLES:
            raise LtdataError(f"unknown instruction grammar {self.style!r}; choose from {', '.join(STYLES)}")
        if self.delay_reward_steps < 0:
            raise LtdataError("delay_reward_steps must be >= 0")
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
        self._pool, self._n_play = block_pool(config.block_set)
        self._in_play: tuple[str, ...] = self._pool[: self._n_play]
        self._build_world()
        self._renderer = make_renderer(config.render_mode, self._client, self._scene(), (h, w))
        self.rgb_observations = config.render_mode != "none"  # whether observations carry `rgb`
        self._video_renderer = None
        self._sized_renderers: dict[tuple[int, int], Any] = {}
        self._target = np.array([np.mean(RESET_X), 0.0])
        self._time_s = 0.0
        self._goal_steps = 0
        self.task: Task | None = None
        self.instruction = ""
        self._rng = np.random.default_rng()

    # --- world -------------------------------------------------------------------------------
    def _build_world(self) -> None:
        """Floor, board, arm at its initial pose holding it, effector, blocks parked 0.1 m apart."""
        cid = self._client
        p.setGravity(0, 0, C.GRAVITY, physicsClientId=cid)
        p.setTimeStep(C.TIME_STEP, physicsClientId=cid)
        self._plane, self._board = add_static_scene(cid)
        self._arm = p.loadURDF(C.ARM_URDF, [0, 0, 0], useFixedBase=True, physicsClientId=cid)
        self._joints = list(range(1, C.ARM_JOINTS + 1))  # joint 0 fixes link_base to the world
        for j, q in zip(self._joints, C.INITIAL_JOINT_POSITIONS):
            p.changeDynamics(self._arm, j, linearDamping=0, angularDamping=0, physicsClientId=cid)
            p.resetJointState(self._arm, j, q, physicsClientId=cid)
        self._drive(list(C.INITIAL_JOINT_POSITIONS))
        pos, orn = p.getLinkState(self._arm, C.ARM_TIP_LINK, computeForwardKinematics=True, physicsClientId=cid)[:2]
        self._effector = add_effector(cid, pos, orn)
        self._effector_joint = p.createConstraint(self._arm, C.ARM_TIP_LINK, self._effector, -1, p.JOINT_FIXED,
                                                  [0, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=cid)
        p.changeConstraint(self._effector_joint, maxForce=C.EFFECTOR_CONSTRAINT_FORCE, physicsClientId=cid)
        self._block_ids = {b: create_block(p, cid, b) for b in self._pool}
        self._park(self._pool)

    def _park(self, blocks) -> None:
        for k, b in enumerate(blocks):
            where = [C.PARK_XY[0] + 0.1 * k, C.PARK_XY[1], 0.0]
            p.resetBasePositionAndOrientation(self._block_ids[b], where, [0, 0, 0, 1], physicsClientId=self._client)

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
    def _ik(self, xy: np.ndarray) -> list[float]:
        """Joint angles putting link 6 at (x, y, EFFECTOR_HEIGHT) pointing down, from the current
        pose: rest poses (0, 0, joints 3-6 as they are), wide joint ranges, 100 iterations."""
        current = self.joint_positions()
        lim = C.IK_JOINT_LIMIT
        q = p.calculateInverseKinematics(self._arm, C.ARM_TIP_LINK, [float(xy[0]), float(xy[1]), C.EFFECTOR_HEIGHT],
                                         C.EFFECTOR_DOWN_QUATERNION, lowerLimits=[-lim] * C.ARM_JOINTS,
                                         upperLimits=[lim] * C.ARM_JOINTS, jointRanges=[lim] * C.ARM_JOINTS,
                                         restPoses=[0.0, 0.0] + current[2:].tolist(), maxNumIterations=C.IK_ITERATIONS,
                                         residualThreshold=C.IK_RESIDUAL, physicsClientId=self._client)
        return list(q)[: C.ARM_JOINTS]

    def _drive(self, joints: list[float]) -> None:
        p.setJointMotorControlArray(self._arm, self._joints, p.POSITION_CONTROL, targetPositions=joints,
                                    forces=[C.JOINT_FORCE] * C.ARM_JOINTS, physicsClientId=self._client)

    def command(self, action: np.ndarray) -> np.ndarray:
        """Apply one control action: move the commanded target (clipped to the board) and run IK once.
        ltdata mode clips the action to the action space first; parity mode, like the public env, does not."""
        a = np.asarray(action, dtype=np.float64).reshape(2)
        if self.config.mode == "ltdata":
            a = np.clip(a, -C.ACTION_LIMIT, C.ACTION_LIMIT)
        self.set_target(self._target + a)
        return self._target.copy()

    def set_target(self, xy: np.ndarray) -> None:
        self._target = np.clip(np.asarray(xy, dtype=np.float64).reshape(2), LOW, HIGH)
        self._drive(self._ik(self._target))

    def substep(self) -> None:
        """Advance physics by one 1/240 s substep."""
        p.stepSimulation(physicsClientId=self._client)
        self._time_s += C.TIME_STEP

    def _settle(self, substeps: int) -> None:
        for _ in range(substeps):
            p.stepSimulation(physicsClientId=self._client)

    # --- gym API -------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """options: "family" (overrides the config's), "condition" (a Condition to pose), "layout"
        (a Layout to restore instead of drawing one), "instruction" (free play's text), "lead_in_substeps"
        (uncommanded physics substeps after the reset, before the first observation is rendered)."""
        super().reset(seed=seed)
        options = options or {}
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        condition: Condition | None = options.get("condition")
        family = condition.family if condition is not None else options.get("family", self.config.family)
        self._fresh_world()
        self.task = None
        if options.get("layout") is not None:
            self._restore_layout(options["layout"])
            if condition is not None:
                self.task = self._pose(condition)
            elif family is not None:
                self.task = sample_task(self._rng, family, self.state(), None, self.config.style)
                if self.task is None:
                    raise LtdataError(f"the given layout cannot host a {family} task")
        else:
            self._draw_layout(family, condition)
        self._time_s = 0.0
        self._goal_steps = 0
        self.instruction = self.task.instruction if self.task else options.get("instruction", "")
        for _ in range(options.get("lead_in_substeps", 0)):
            self.substep()
        return self.observation(), self._info()

    def _pose(self, condition: Condition) -> Task:
        """The condition bound to the current state as it is (no bounds or solved test)."""
        s = self.state()
        if condition.block not in s.blocks or (condition.other and condition.other not in s.blocks):
            raise LtdataError(f"condition {condition.label()} names a block the layout does not hold "
                              f"({', '.join(s.blocks)})")
        avoid = neighbours(s, condition.block) if condition.family == "separate" else ()
        text = generate(self._rng, self.config.style, condition.wording(s.blocks, avoid))
        return bind_task(condition, s, text, avoid)

    def _fresh_world(self) -> None:
        """A freshly built world, so an episode never depends on the ones before (PyBullet's
        restoreState, which the public env uses, leaves solver warm-start state behind: ~5e-5 m)."""
        p.resetSimulation(physicsClientId=self._client)
        self._build_world()

    def _draw_layout(self, family: str | None, condition: Condition | None) -> None:
        rng = self._rng
        if self._n_play < len(self._pool):
            idx = np.sort(rng.choice(len(self._pool), self._n_play, replace=False))
            self._in_play = tuple(self._pool[i] for i in idx)
        self._settle(C.PARK_SUBSTEPS)
        start = rng.uniform([RESET_X[0], RESET_Y[0]], [RESET_X[1], RESET_Y[1]])
        self.set_target(start)
        self._settle(C.ARM_SUBSTEPS)
        for _ in range(C.MAX_RESET_TRIES):
            self._drop_blocks()
            self._settle(C.SETTLE_SUBSTEPS)
            if family is None:
                return
            self.task = sample_task(rng, family, self.state(), condition, self.config.style)
            if self.task is not None:
                return
        raise LtdataError(f"no layout of {self.config.block_set} hosts {condition.label() if condition else family} "
                          f"after {C.MAX_RESET_TRIES} tries")

    def _drop_blocks(self) -> None:
        """Each block in play at a uniform pose in the reset box, > MIN_BLOCK_SEPARATION from the
        blocks before it and > MIN_EFFECTOR_CLEARANCE from the target (PLACE_TRIES each, else the
        whole layout is drawn again)."""
        rng = self._rng
        lo, hi = np.array([RESET_X[0], RESET_Y[0]]), np.array([RESET_X[1], RESET_Y[1]])
        for _ in range(C.MAX_RESET_TRIES):
            placed: list[np.ndarray] = []
            for _ in self._in_play:
                for _ in range(C.PLACE_TRIES):
                    xy = rng.uniform(lo, hi)
                    if (all(np.hypot(*(xy - q)) > C.MIN_BLOCK_SEPARATION for q in placed)
                            and np.hypot(*(xy - self._target)) > C.MIN_EFFECTOR_CLEARANCE):
                        placed.append(xy)
                        break
                else:
                    break
            if len(placed) == self._n_play:
                break
        else:
            raise LtdataError(f"could not place {self._n_play} blocks in the reset box")
        yaws = rng.uniform(0.0, 2 * math.pi, self._n_play)
        for b, xy, yaw in zip(self._in_play, placed, yaws):
            orn = p.getQuaternionFromEuler([0, 0, float(yaw)])
            p.resetBasePositionAndOrientation(self._block_ids[b], [*xy, 0.0], orn, physicsClientId=self._client)
        self._park([b for b in self._pool if b not in self._in_play])

    def _restore_layout(self, layout: Layout) -> None:
        unknown = [b for b in layout.blocks if b not in self._block_ids]
        if unknown or len(set(layout.blocks)) != len(layout.blocks):
            raise LtdataError(f"layout names blocks outside {self.config.block_set} (or twice): {', '.join(unknown)}")
        cid = self._client
        self._in_play = tuple(layout.blocks)
        self._park([b for b in self._pool if b not in self._in_play])
        for b, pose in zip(layout.blocks, np.asarray(layout.block_pose, float)):
            p.resetBasePositionAndOrientation(self._block_ids[b], pose[:3].tolist(), pose[3:].tolist(),
                                              physicsClientId=cid)
        for j, q in zip(self._joints, np.asarray(layout.joints, float)):
            p.resetJointState(self._arm, j, float(q), physicsClientId=cid)
        self._drive([float(q) for q in layout.joints])
        if layout.effector_pose is not None:
            pose = np.asarray(layout.effector_pose, float)
            p.resetBasePositionAndOrientation(self._effector, pose[:3].tolist(), pose[3:].tolist(), physicsClientId=cid)
        else:
            pos, orn = p.getLinkState(self._arm, C.ARM_TIP_LINK, computeForwardKinematics=True, physicsClientId=cid)[:2]
            p.resetBasePositionAndOrientation(self._effector, pos, orn, physicsClientId=cid)
        self._target = np.clip(np.asarray(layout.target_xy, float), LOW, HIGH)

    def layout(self) -> Layout:
        """The world as it is now, for `reset(options={"layout": ...})`."""
        cid = self._client
        poses = [np.concatenate(p.getBasePositionAndOrientation(self._block_ids[b], physicsClientId=cid))
                 for b in self._in_play]
        eff = np.concatenate(p.getBasePositionAndOrientation(self._effector, physicsClientId=cid))
        return Layout(self._in_play, np.array(poses), self._target.copy(), self.joint_positions(), eff)

    def step(self, action: np.ndarray, on_substep: Callable[[LanguageTableEnv], None] | None = None):
        """One control step; `on_substep(env)` runs after every physics substep (e.g. to log at 100+ Hz)."""
        self.command(action)
        for _ in range(self.substeps_per_step):
            self.substep()
            if on_substep is not None:
                on_substep(self)
        success = self._rewarded()
        reward = C.GOAL_REWARD[self.config.mode] if success else 0.0
        return self.observation(), reward, success, False, self._info(success)

    def _rewarded(self) -> bool:
        """The public rewards' delay: in the goal region, success once it has been there on
        `delay_reward_steps` earlier steps (the count is not reset on leaving, as in the public env)."""
        if self.task is None or not self.task.success(self.state()):
            return False
        if self._goal_steps >= self.config.delay_reward_steps:
            return True
        self._goal_steps += 1
        return False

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

    def effector_xy(self) -> np.ndarray:
        """The measured effector: link 6's centre of mass (the public env's forward kinematics)."""
        pos = p.getLinkState(self._arm, C.ARM_TIP_LINK, computeForwardKinematics=True, physicsClientId=self._client)[0]
        return np.array(pos[:2], float)

    def state(self) -> SimState:
        cid = self._client
        xy, yaw = [], []
        for b in self._in_play:
            pos, orn = p.getBasePositionAndOrientation(self._block_ids[b], physicsClientId=cid)
            xy.append(pos[:2])
            yaw.append(p.getEulerFromQuaternion(orn)[2])
        return SimState(self._in_play, np.array(xy, float), np.array(yaw, float), self.effector_xy(),
                        self._target.copy(), self._time_s)

    def observation(self) -> dict[str, np.ndarray]:
        obs = {
            EFFECTOR.sim: self.effector_xy().astype(np.float32),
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
        states = p.getJointStates(self._arm, self._joints, physicsClientId=self._client)
        return np.array([st[0] for st in states], float)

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
