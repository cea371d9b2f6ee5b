"""The scripted play operator: long-horizon prompts carried out as chains of oracle sub-behaviours.

Like the paper's collection, an operator is shown a long-horizon prompt ("put the blocks in a
vertical line", "group the blocks by color", ...) and works at it with no resets. Here each prompt
expands into task conditions of the benchmark families (push A to B, to a location, in a
direction, to a side of B, separate), each bound to the state it starts from (`tasks.bind_task`)
and driven by the oracle's push planner at its 10 Hz (targets streamed in between), with a
per-behaviour speed. A
behaviour ends on success (by its family's rule), on a timeout, or because the operator abandons
it; the operator then lets go (holds the effector where it is) and pauses briefly. Failures stay.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..workspace import TARGET_X, TARGET_Y
from . import constants as C
from .instructions import generate
from .oracle import PushParams, block_radius, next_target
from .state import SimState
from .tasks import Condition, Task, bind_task, neighbours

CORNERS = ("top_left", "top_right", "bottom_left", "bottom_right")
# Each kind of long-horizon prompt and how a person might phrase it.
PROMPTS: dict[str, tuple[str, ...]] = {
    "horizontal_line": ("put the blocks in a horizontal line", "make a line of blocks from left to right"),
    "vertical_line": ("put the blocks in a vertical line", "make a line of blocks from top to bottom"),
    "group_colour": ("group the blocks by color", "put blocks of the same color together"),
    "corners": ("push the blocks into the corners", "put each block in a different corner"),
    "square": ("make a square out of four blocks", "arrange blocks in a square"),
    "triangle": ("make a triangle out of three blocks", "arrange blocks in a triangle"),
    "gather": ("gather blocks in the middle of the board", "make a pile of blocks in the center"),
    "spread": ("spread the blocks out over the board", "move the blocks apart from each other"),
}
# A block counts as usable when the effector can still get round it: inside the clip box, inset.
REACH_INSET = 0.03


@dataclass(frozen=True)
class PlayParams:
    """How the operator behaves (times in seconds)."""

    max_behaviour_s: float = 10.0  # give up (a failure) after this long
    abandon_share: float = 0.08  # behaviours dropped half way, as people change their mind
    pause_s: tuple[float, float] = (0.3, 1.2)  # looking at the board between behaviours
    approach_speed: tuple[float, float] = (0.25, 0.4)  # m/s, drawn per behaviour
    push_speed: tuple[float, float] = (0.12, 0.22)
    plan_hz: float = C.DEFAULT_CONTROL_RATE_HZ  # how often the oracle replans (the rate it is tuned for)
    # People do not move at constant speed: speeds swell and ebb by this share at 0.4-1.2 Hz.
    speed_wobble: float = 0.6


@dataclass
class Behaviour:
    """One executed sub-behaviour; times are physics substep indices from the episode start."""

    index: int
    prompt: int  # index into the episode's prompts
    task: Task
    start: int
    end: int = -1
    outcome: str = ""  # success | timeout | abandoned
    success: bool = False  # the family's rule on the state at `end`

    @property
    def condition(self) -> Condition:
        return self.task.condition


@dataclass(frozen=True)
class Prompt:
    kind: str
    text: str
    start: int  # substep


def usable(s: SimState, block: str) -> bool:
    x, y = s.xy(block)
    return (TARGET_X[0] + REACH_INSET <= x <= TARGET_X[1] - REACH_INSET
            and TARGET_Y[0] + REACH_INSET <= y <= TARGET_Y[1] - REACH_INSET)


def _reachable(task: Task, s: SimState) -> bool:
    """The pre-push pose behind the block (on the goal line) lies inside the clip box."""
    if task.family == "point2block":
        return True
    block = s.xy(task.block)
    goal = task.goal_point(s)
    d = goal - block
    n = float(np.hypot(*d))
    if n < 1e-9:
        return False
    pre = block - d / n * (C.EFFECTOR_RADIUS + block_radius(task.block) + 0.01)
    return TARGET_X[0] <= pre[0] <= TARGET_X[1] and TARGET_Y[0] <= pre[1] <= TARGET_Y[1]


def feasible(task: Task, s: SimState) -> bool:
    """Worth starting: every named block usable, not already solved, and the push can begin."""
    c = task.condition
    if not usable(s, c.block) or (c.other and not usable(s, c.other)):
        return False
    if c.family == "block2block" and float(np.hypot(*(s.xy(c.block) - s.xy(c.other)))) < C.BLOCK2BLOCK_START_MIN:
        return False
    if c.family == "separate" and not task.avoid:
        return False
    return not task.success(s) and _reachable(task, s)


def _direction_name(v: np.ndarray) -> str:
    names = list(C.DIRECTIONS)
    vecs = np.array([C.DIRECTIONS[n] for n in names])
    return names[int(np.argmax(vecs @ np.asarray(v, float)))]


def plan_prompt(kind: str, s: SimState, rng: np.random.Generator) -> list[Condition]:
    """The sub-goals (task conditions) of one long-horizon prompt on the current layout."""
    blocks = [b for b in s.blocks if usable(s, b)]
    rng.shuffle(blocks)
    if len(blocks) < 2:
        return [Condition("block2absolutelocation", b, where="center") for b in blocks]
    if kind in ("horizontal_line", "vertical_line"):
        axis, side = (1, "right") if kind == "horizontal_line" else (0, "bottom")
        chosen = sorted(blocks[: int(rng.integers(3, 5))], key=lambda b: s.xy(b)[axis])
        return [Condition("block2blockrelativelocation", b, a, side) for a, b in zip(chosen, chosen[1:])]
    if kind == "group_colour":
        by_colour: dict[str, list[str]] = {}
        for b in blocks:
            by_colour.setdefault(b.split("_", 1)[0], []).append(b)
        out = []
        for members in by_colour.values():
            out += [Condition("block2block", b, members[0]) for b in members[1:]]
        return out[: int(rng.integers(2, 5))]
    if kind == "corners":
        corners = list(CORNERS)
        rng.shuffle(corners)
        picked = corners[: int(rng.integers(2, 5))]
        return [Condition("block2absolutelocation", b, where=w) for b, w in zip(blocks, picked)]
    if kind in ("square", "triangle"):
        a, b, c, *rest = blocks + [None] * 3
        out = [Condition("block2blockrelativelocation", b, a, "right")]
        if c is not None:
            out.append(Condition("block2blockrelativelocation", c, a, "bottom"))
        if kind == "square" and rest and rest[0] is not None:
            out.append(Condition("block2blockrelativelocation", rest[0], c, "right"))
        return out
    if kind == "gather":
        first, others = blocks[0], blocks[1: int(rng.integers(2, 4))]
        return ([Condition("block2absolutelocation", first, where="center")]
                + [Condition("block2block", b, first) for b in others])
    # spread: separate the most crowded block, then push a few blocks away from the middle
    centre = np.mean([s.xy(b) for b in blocks], axis=0)
    out = []
    for b in blocks[: int(rng.integers(2, 4))]:
        away = _direction_name(s.xy(b) - centre + rng.normal(0, 0.02, 2))
        out.append(Condition("block2relativelocation", b, where=away,
                             distance="near"))
    pairs = sorted((float(np.hypot(*(s.xy(a) - s.xy(b)))), a, b) for a in blocks for b in blocks if a != b)
    if pairs and pairs[0][0] < C.SEPARATE_NEIGHBOUR:
        out.insert(0, Condition("separate", pairs[0][1], pairs[0][2]))
    return out


@dataclass
class PlayOperator:
    """Decides every streamed commanded target; keeps the prompts and behaviours it ran."""

    rng: np.random.Generator
    params: PlayParams = PlayParams()
    prompts: list[Prompt] = field(default_factory=list)
    behaviours: list[Behaviour] = field(default_factory=list)
    _queue: list[Condition] = field(default_factory=list)
    _current: Behaviour | None = None
    _push: PushParams = PushParams()
    _deadline: int = 0
    _abandon_at: int = -1
    _resume_at: int = 0
    _leg: tuple = (None, None, 0, 0)  # (from xy, waypoint xy, first substep, arrival substep)
    _wobble: tuple[float, float] = (0.0, 0.0)  # (Hz, phase) of this behaviour's speed swell

    def _substeps(self, seconds: float) -> int:
        return int(round(seconds / C.TIME_STEP))

    def _finish(self, s: SimState, substep: int, outcome: str) -> None:
        b = self._current
        b.end, b.outcome, b.success = substep, outcome, bool(b.task.success(s))
        self.behaviours.append(b)
        self._current = None
        self._resume_at = substep + self._substeps(float(self.rng.uniform(*self.params.pause_s)))

    def _next_prompt(self, s: SimState, substep: int) -> None:
        kind = list(PROMPTS)[int(self.rng.integers(len(PROMPTS)))]
        texts = PROMPTS[kind]
        self.prompts.append(Prompt(kind, texts[int(self.rng.integers(len(texts)))], substep))
        self._queue = plan_prompt(kind, s, self.rng)

    def _start_next(self, s: SimState, substep: int) -> None:
        for _ in range(4):  # a few prompts may turn out to hold nothing feasible on this layout
            if not self._queue:
                self._next_prompt(s, substep)
            while self._queue:
                cond = self._queue.pop(0)
                avoid = neighbours(s, cond.block) if cond.family == "separate" else ()
                task = bind_task(cond, s, generate(self.rng, "ltdata", cond.wording(s.blocks, avoid)))
                if feasible(task, s):
                    self._begin(task, substep)
                    return
        cond = Condition("point2block", s.blocks[int(self.rng.integers(len(s.blocks)))])
        task = bind_task(cond, s, generate(self.rng, "ltdata", cond.wording(s.blocks)))
        if not task.success(s):
            self._begin(task, substep)
        else:  # nothing to do: look a little longer
            self._resume_at = substep + self._substeps(self.params.pause_s[1])

    def _begin(self, task: Task, substep: int) -> None:
        p = self.params
        self._current = Behaviour(len(self.behaviours), len(self.prompts) - 1, task, substep)
        self._push = PushParams(approach_speed=float(self.rng.uniform(*p.approach_speed)),
                                push_speed=float(self.rng.uniform(*p.push_speed)))
        self._deadline = substep + self._substeps(p.max_behaviour_s)
        self._abandon_at = -1
        self._leg = (None, None, substep, substep)  # plan at once
        self._wobble = (float(self.rng.uniform(0.4, 1.2)), float(self.rng.uniform(0, 2 * np.pi)))
        if self.rng.random() < p.abandon_share:
            self._abandon_at = substep + self._substeps(float(self.rng.uniform(1.0, 0.8 * p.max_behaviour_s)))

    def act(self, s: SimState, substep: int) -> np.ndarray:
        """The next commanded target (absolute xy). Targets stream (as from a joystick): the oracle
        plans a waypoint every 1/plan_hz s and the commands in between glide towards it."""
        b = self._current
        if b is not None:
            if b.task.success(s):
                self._finish(s, substep, "success")
            elif substep >= self._deadline:
                self._finish(s, substep, "timeout")
            elif 0 <= self._abandon_at <= substep:
                self._finish(s, substep, "abandoned")
            if self._current is None:  # let go: stop where the effector is
                return s.effector_xy.copy()
        if self._current is None:
            if substep < self._resume_at:
                return s.target_xy.copy()
            self._start_next(s, substep)
            if self._current is None:
                return s.target_xy.copy()
        if substep >= self._leg[3]:
            task, rate = self._current.task, self.params.plan_hz
            f, phase = self._wobble
            t = (substep - self._current.start) * C.TIME_STEP
            k = 1.0 + self.params.speed_wobble * np.sin(2 * np.pi * f * t + phase)
            push = replace(self._push, approach_speed=self._push.approach_speed * k,
                           push_speed=self._push.push_speed * k)
            goal = next_target(task, s, rate, push)
            self._leg = (s.target_xy.copy(), goal, substep, substep + self._substeps(1.0 / rate))
        a, z, t0, t1 = self._leg
        return a + (z - a) * min(1.0, (substep - t0) / max(t1 - t0, 1))

    def close(self, s: SimState, substep: int) -> None:
        """The episode ends: a behaviour still running counts as abandoned."""
        if self._current is not None:
            self._finish(s, substep, "abandoned")
