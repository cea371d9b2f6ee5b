"""A scripted push planner: the evaluator's sanity check and the demonstrator for simulated play.

Each control step it replans from the true state. The pushed block's route to its goal goes
round the other blocks (a shortest path on a visibility graph of points circling each one); the
effector pushes the block towards the route's next corner from behind it, and to get behind it
the effector follows its own shortest path round every block. `next_target` is a pure function of
(task, state) so a collector can chain behaviours; `OraclePolicy` wraps it in the `Policy`
protocol with privileged access to an env's state and task.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

from ..policy.baselines import InstructedPolicy
from ..schema import EFFECTOR_TARGET
from ..workspace import TARGET_X, TARGET_Y
from . import constants as C
from .blocks import block_mesh, shape_of
from .state import SimState
from .tasks import Task, side_points

RING_POINTS = 12  # graph nodes around each obstacle


@dataclass(frozen=True)
class PushParams:
    """Speeds in m/s (converted to per-step moves at the control rate) and clearances in metres."""

    approach_speed: float = 0.4
    push_speed: float = 0.2
    margin: float = 0.004  # gap kept between effector and block when arriving behind it
    block_clearance: float = 0.006  # extra gap between the pushed block's route and other blocks
    effector_clearance: float = 0.006  # extra gap between the effector's route and blocks
    align_tolerance: float = 0.008  # lateral error under which pushing starts / continues
    slow_radius: float = 0.05  # within this of its goal the block is pushed at half speed


def block_radius(block: str) -> float:
    return block_mesh(shape_of(block)).radius


def _unit(v: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    n = float(np.hypot(*v))
    if n < 1e-9:
        return np.array([1.0, 0.0]) if fallback is None else fallback
    return v / n


def _toward(current: np.ndarray, goal: np.ndarray, max_move: float) -> np.ndarray:
    delta = goal - current
    n = float(np.hypot(*delta))
    return goal if n <= max_move else current + delta * (max_move / n)


def _segments_clear(p: np.ndarray, q: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """(len(p), len(q)) booleans: does segment p_i -> q_j keep out of every disc?"""
    if len(centres) == 0:
        return np.ones((len(p), len(q)), bool)
    d = q[None, :, :] - p[:, None, :]  # (P, Q, 2)
    rel = centres[None, None, :, :] - p[:, None, None, :]  # (P, 1, K, 2)
    dd = np.maximum(np.sum(d * d, axis=-1), 1e-18)[:, :, None]
    t = np.clip(np.sum(rel * d[:, :, None, :], axis=-1) / dd, 0.0, 1.0)  # (P, Q, K)
    closest = p[:, None, None, :] + t[..., None] * d[:, :, None, :]
    gap = np.hypot(*(closest - centres[None, None]).transpose(3, 0, 1, 2))
    return np.all(gap >= radii[None, None, :], axis=-1)


def route(start: np.ndarray, goal: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> list[np.ndarray]:
    """The shortest path from start to goal keeping out of the discs (and inside the target box),
    as its corners after start; [goal] when the way is clear or no path exists. Discs holding the
    start or the goal are left out (the public oracle drops obstacles at its goal too)."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    keep = (np.hypot(*(centres - start).T) > radii) & (np.hypot(*(centres - goal).T) > radii) if len(centres) else []
    centres, radii = (centres[keep], radii[keep]) if len(centres) else (centres, radii)
    if _segments_clear(start[None], goal[None], centres, radii)[0, 0]:
        return [goal]
    a = 2 * math.pi * np.arange(RING_POINTS) / RING_POINTS
    ring = np.stack([np.cos(a), np.sin(a)], 1) / math.cos(math.pi / RING_POINTS)  # polygon outside the circle
    nodes = (centres[:, None, :] + (radii[:, None, None] * 1.02) * ring[None]).reshape(-1, 2)
    lo, hi = np.array([TARGET_X[0], TARGET_Y[0]]), np.array([TARGET_X[1], TARGET_Y[1]])
    inside_box = np.all((nodes >= lo) & (nodes <= hi), axis=1)
    free = np.all(np.hypot(*(nodes[:, None] - centres[None]).transpose(2, 0, 1)) >= radii[None] * 0.999, axis=1)
    pts = np.concatenate([start[None], goal[None], nodes[inside_box & free]])
    ok = _segments_clear(pts, pts, centres, radii * 0.999)
    length = np.hypot(*(pts[:, None] - pts[None]).transpose(2, 0, 1))
    best, prev, heap = {0: 0.0}, {}, [(0.0, 0)]
    while heap:
        cost, i = heapq.heappop(heap)
        if i == 1:
            break
        if cost > best.get(i, math.inf):
            continue
        for j in np.nonzero(ok[i])[0]:
            c = cost + length[i, j]
            if c < best.get(int(j), math.inf):
                best[int(j)], prev[int(j)] = c, i
                heapq.heappush(heap, (c, int(j)))
    if 1 not in prev:
        return [goal]
    path, k = [], 1
    while k != 0:
        path.append(pts[k])
        k = prev[k]
    return path[::-1]


def aim_point(task: Task, s: SimState) -> np.ndarray:
    """Where the oracle pushes the block (point2block: where it moves the effector). For
    block2blockrelativelocation: the nearest candidate point at least 0.06 m from the anchor
    block (nearer ones would need the anchor pushed), else the farthest."""
    if task.family != "block2blockrelativelocation":
        return task.goal_point(s)
    pts = side_points(s.xy(task.condition.other), task.condition.where)
    far = np.hypot(*(pts - s.xy(task.condition.other)).T)
    ok = far >= 0.06
    if not ok.any():
        return pts[-1]
    cand = pts[ok]
    return cand[int(np.argmin(np.hypot(*(cand - s.xy(task.block)).T)))]


def next_target(task: Task, s: SimState, rate_hz: float, params: PushParams = PushParams()) -> np.ndarray:
    """The next commanded effector target for the task from state s."""
    target = np.asarray(s.target_xy, float)
    if task.family == "point2block":
        return _toward(target, s.xy(task.block), params.approach_speed / rate_hz)
    block = s.xy(task.block)
    r_block = block_radius(task.block)
    # Obstacles: every other block (block2block's target is where the block goes: not one).
    goal_block = task.condition.other if task.family == "block2block" else None
    others = [b for b in s.blocks if b not in (task.block, goal_block)]
    centres = np.array([s.xy(b) for b in others]).reshape(-1, 2)
    r_others = np.array([block_radius(b) for b in others])
    goal = aim_point(task, s)
    corner = route(block, goal, centres, r_others + r_block + params.block_clearance)[0]
    d = _unit(corner - block)
    reach = C.EFFECTOR_RADIUS + r_block + params.margin  # effector centre behind the block
    rel = target - block
    along = float(rel @ d)
    lateral = float(np.hypot(*(rel - along * d)))
    if along < -0.6 * reach and lateral < params.align_tolerance + 0.25 * max(0.0, -along - reach):
        # Behind the block and on the line: push through it (aim a step past the contact point).
        remaining = float(np.hypot(*(goal - block)))
        push = params.push_speed / rate_hz * (0.5 if remaining < params.slow_radius else 1.0)
        aim = block - d * reach + d * min(push * 2.0, remaining + push)
        return _toward(target, aim, push)
    pre = block - d * (reach + 0.5 * params.margin)
    obstacles = np.concatenate([centres, block[None]])
    radii = np.concatenate([r_others + C.EFFECTOR_RADIUS + params.effector_clearance, [reach - 0.5 * params.margin]])
    return _toward(target, route(target, pre, obstacles, radii)[0], params.approach_speed / rate_hz)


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
        if task is None:
            return np.zeros(2, np.float32)
        target = np.asarray(observation[EFFECTOR_TARGET.sim], float)
        nxt = next_target(task, state, self.control_rate_hz, self.params)
        return np.clip(nxt - target, -C.ACTION_LIMIT, C.ACTION_LIMIT).astype(np.float32)
