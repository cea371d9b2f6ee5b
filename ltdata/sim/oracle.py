"""A scripted push planner: the evaluator's sanity check and the demonstrator for simulated play.

Each control step it replans from the current state: go around the block to the pre-push pose
(behind the block, on the line from the goal through the block), then push along that line.
The sub-behaviours (`push_target`, `point_target`) are pure functions of positions so a
collector can chain them; `OraclePolicy` wraps them in the `Policy` protocol with privileged
access to the environment's state and task.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..policy.baselines import InstructedPolicy
from ..schema import EFFECTOR_TARGET
from . import constants as C
from .blocks import block_mesh, shape_of


@dataclass(frozen=True)
class PushParams:
    """Speeds in m/s (converted to per-step moves at the control rate) and clearances in metres."""

    approach_speed: float = 0.4
    push_speed: float = 0.2
    margin: float = 0.004  # gap kept between effector and block when arriving behind it
    clearance: float = 0.025  # extra sideways clearance when going around a block
    align_tolerance: float = 0.008  # lateral error under which pushing starts / continues


def _unit(v: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    n = float(np.hypot(*v))
    if n < 1e-9:
        return np.array([1.0, 0.0]) if fallback is None else fallback
    return v / n


def _toward(current: np.ndarray, goal: np.ndarray, max_move: float) -> np.ndarray:
    delta = goal - current
    n = float(np.hypot(*delta))
    return goal if n <= max_move else current + delta * (max_move / n)


def push_target(target: np.ndarray, block_xy: np.ndarray, goal: np.ndarray, block_radius: float,
                rate_hz: float, params: PushParams = PushParams()) -> np.ndarray:
    """The next commanded effector target for pushing the block at `block_xy` towards `goal`."""
    target, block_xy, goal = (np.asarray(a, float) for a in (target, block_xy, goal))
    d = _unit(goal - block_xy)
    reach = C.EFFECTOR_RADIUS + block_radius + params.margin  # effector centre behind the block
    rel = target - block_xy
    along = float(rel @ d)
    perp = rel - along * d
    lateral = float(np.hypot(*perp))
    approach = params.approach_speed / rate_hz
    push = params.push_speed / rate_hz
    if along < -0.6 * reach and lateral < params.align_tolerance + 0.25 * max(0.0, -along - reach):
        # Behind the block and on the line: push through it (aim a step past the contact point).
        remaining = float(np.hypot(*(goal - block_xy)))
        aim = block_xy - d * reach + d * min(push * 2.0, remaining + push)
        return _toward(target, aim, push)
    if along > -0.6 * reach:
        # Beside or in front of the block: swing round it at a safe distance.
        side = _unit(perp, np.array([-d[1], d[0]]))
        waypoint = block_xy + side * (reach + params.clearance) - d * 0.7 * reach
        return _toward(target, waypoint, approach)
    return _toward(target, block_xy - d * (reach + 0.5 * params.margin), approach)


def point_target(target: np.ndarray, goal: np.ndarray, rate_hz: float, params: PushParams = PushParams()) -> np.ndarray:
    """The next commanded target for moving the effector to `goal`."""
    return _toward(np.asarray(target, float), np.asarray(goal, float), params.approach_speed / rate_hz)


def block_radius(block: str) -> float:
    return block_mesh(shape_of(block)).radius


class OraclePolicy(InstructedPolicy):
    """The push planner as a `Policy`; it reads the env's true state and task (privileged)."""

    image_size = (C.IMAGE_HEIGHT, C.IMAGE_WIDTH)
    observation_keys = (EFFECTOR_TARGET.sim,)

    def __init__(self, env, params: PushParams = PushParams()):
        self.env = env
        self.params = params
        self.control_rate_hz = env.control_rate_hz

    def act(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        task, state = self.env.task, self.env.state()
        target = np.asarray(observation[EFFECTOR_TARGET.sim], float)
        if task is None:
            return np.zeros(2, np.float32)
        if task.family == "point2block":
            nxt = point_target(target, state.xy(task.block), self.control_rate_hz, self.params)
        else:
            nxt = push_target(target, state.xy(task.block), task.goal_point(state), block_radius(task.block),
                              self.control_rate_hz, self.params)
        return np.clip(nxt - target, -C.ACTION_LIMIT, C.ACTION_LIMIT).astype(np.float32)
