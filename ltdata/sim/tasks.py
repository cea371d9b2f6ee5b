"""Task families: condition enumeration, sampling at reset, success rules and goal geometry.

Success rules and sampling follow the public Language-Table rewards exactly (google-research/language-table,
language_table/environments/rewards/*.py, one module per family):
strict `<` tests on xy distances between block centres, the anchor-drag test of
block2blockrelativelocation is `>`, point2block measures from the commanded effector target.
Relative, block-to-block-relative and separate targets are drawn again (up to TASK_TRIES times)
while they fall outside the reset box; a layout where no draw fits is refused.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import LtdataError
from ..workspace import RESET_X, RESET_Y
from . import constants as C
from .blocks import block_mesh, shape_of
from .grammar import Wording
from .instructions import generate
from .state import SimState

ALL_FAMILIES = C.BENCHMARK_FAMILIES + C.EXTRA_FAMILIES


@dataclass(frozen=True)
class Condition:
    """One task condition: family, the block to move, a second block and/or a place name."""

    family: str
    block: str
    other: str | None = None
    where: str | None = None  # absolute location, direction or side name
    distance: str | None = None  # block2relativelocation: "near" (0.15 m) or "far" (0.25 m)

    def label(self) -> str:
        return " ".join(x for x in (self.family, self.block, self.other, self.where, self.distance) if x)

    def wording(self, board: tuple[str, ...], avoid: tuple[str, ...] = ()) -> Wording:
        return Wording(self.family, self.block, self.other, self.where, self.distance, avoid, tuple(board))


def check_families(families: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    bad = [f for f in families if f not in ALL_FAMILIES]
    if bad:
        raise LtdataError(f"unknown task family {', '.join(bad)}; choose from {', '.join(ALL_FAMILIES)}")
    return tuple(families)


def conditions(blocks: tuple[str, ...] = C.BLOCK_SETS["BLOCK_8"], families: tuple[str, ...] = C.BENCHMARK_FAMILIES,
               far: bool = False) -> list[Condition]:
    """The paper's task conditions (696 for BLOCK_8 and the five benchmark families).

    separate counts ordered pairs (A, B) of distinct blocks, B being a neighbour of A at reset;
    block2relativelocation counts the 8 directions at the 0.15 m magnitude (`far`: and at 0.25 m).
    """
    distances = list(C.RELATIVE_MAGNITUDES) if far else ["near"]
    out: list[Condition] = []
    pairs = [(a, b) for a in blocks for b in blocks if a != b]
    for fam in check_families(families):
        if fam in ("block2block", "separate"):
            out += [Condition(fam, a, b) for a, b in pairs]
        elif fam == "block2absolutelocation":
            out += [Condition(fam, b, where=w) for b in blocks for w in C.ABSOLUTE_LOCATIONS]
        elif fam == "block2relativelocation":
            out += [Condition(fam, b, where=d, distance=m) for b in blocks for d in C.DIRECTIONS for m in distances]
        elif fam == "block2blockrelativelocation":
            out += [Condition(fam, a, b, s) for a, b in pairs for s in C.SIDE_OFFSETS]
        elif fam == "point2block":
            out += [Condition(fam, b) for b in blocks]
    return out


def _dist(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.hypot(*(np.asarray(a, float) - np.asarray(b, float))))


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.hypot(*v))
    return np.asarray(v, float) / n if n > 1e-12 else np.zeros(2)


def side_points(anchor_xy: np.ndarray, side: str) -> np.ndarray:
    """The SIDE_POINTS candidate centres along 0.5..1.1 x the side's offset from the anchor."""
    t = np.linspace(*C.SIDE_SEGMENT, C.SIDE_POINTS)
    return np.asarray(anchor_xy, float)[None, :] + t[:, None] * np.asarray(C.SIDE_OFFSETS[side])[None, :]


@dataclass(frozen=True)
class Task:
    """A condition bound to an episode: what was fixed at reset (start positions, targets, avoid set)."""

    condition: Condition
    instruction: str
    start_xy: dict[str, np.ndarray] = field(repr=False)
    target_xy: np.ndarray | None = None  # block2relativelocation's fixed target
    avoid: tuple[str, ...] = ()  # separate's neighbours, fixed at reset

    @property
    def family(self) -> str:
        return self.condition.family

    @property
    def block(self) -> str:
        return self.condition.block

    def _centroid(self, s: SimState) -> np.ndarray:
        return np.mean([s.xy(b) for b in self.avoid], axis=0)

    def success(self, s: SimState) -> bool:
        c, fam = self.condition, self.condition.family
        a = s.xy(c.block)
        if fam == "block2block":
            return _dist(a, s.xy(c.other)) < C.BLOCK2BLOCK_SUCCESS
        if fam == "block2absolutelocation":
            radius = C.ABSOLUTE_CENTER_SUCCESS if c.where == "center" else C.ABSOLUTE_SUCCESS
            return _dist(a, C.ABSOLUTE_LOCATIONS[c.where]) < radius
        if fam == "block2relativelocation":
            return _dist(a, self.target_xy) < C.RELATIVE_SUCCESS
        if fam == "block2blockrelativelocation":
            if _dist(s.xy(c.other), self.start_xy[c.other]) > C.SIDE_MAX_DRAG:
                return False
            pts = side_points(s.xy(c.other), c.where)
            return bool(np.min(np.hypot(*(pts - a).T)) < C.SIDE_SUCCESS)
        if fam == "separate":
            return _dist(a, separate_goal(a, self._centroid(s))) < C.SEPARATE_SUCCESS
        if fam == "point2block":
            return _dist(s.target_xy, a) < C.POINT2BLOCK_SUCCESS
        raise LtdataError(f"unknown task family {fam!r}")

    def goal_point(self, s: SimState) -> np.ndarray:
        """Where the moved block (point2block: the effector) should end up, from the current state."""
        c, fam = self.condition, self.condition.family
        a = s.xy(c.block)
        if fam == "block2block":
            return s.xy(c.other).copy()
        if fam == "block2absolutelocation":
            return np.array(C.ABSOLUTE_LOCATIONS[c.where], float)
        if fam == "block2relativelocation":
            return self.target_xy.copy()
        if fam == "block2blockrelativelocation":
            pts = side_points(s.xy(c.other), c.where)
            return pts[int(np.argmin(np.hypot(*(pts - a).T)))]
        if fam == "separate":
            return separate_goal(a, self._centroid(s))
        return a.copy()  # point2block

    def distance_to_goal(self, s: SimState) -> float:
        """How far the moved thing must still travel to enter the success region (0 inside it)."""
        c, fam = self.condition, self.condition.family
        a = s.target_xy if fam == "point2block" else s.xy(c.block)
        if fam == "block2block":
            return max(0.0, _dist(a, s.xy(c.other)) - C.BLOCK2BLOCK_SUCCESS)
        if fam == "block2absolutelocation":
            radius = C.ABSOLUTE_CENTER_SUCCESS if c.where == "center" else C.ABSOLUTE_SUCCESS
            return max(0.0, _dist(a, C.ABSOLUTE_LOCATIONS[c.where]) - radius)
        if fam == "block2relativelocation":
            return max(0.0, _dist(a, self.target_xy) - C.RELATIVE_SUCCESS)
        if fam == "block2blockrelativelocation":
            pts = side_points(s.xy(c.other), c.where)
            return max(0.0, float(np.min(np.hypot(*(pts - a).T))) - C.SIDE_SUCCESS)
        if fam == "separate":
            r = _dist(a, self._centroid(s))
            lo, hi = C.SEPARATE_DISTANCE - C.SEPARATE_SUCCESS, C.SEPARATE_DISTANCE + C.SEPARATE_SUCCESS
            return max(0.0, lo - r, r - hi)
        return max(0.0, _dist(a, s.xy(c.block)) - C.POINT2BLOCK_SUCCESS)  # point2block

    def shortest_path(self, s: SimState) -> float:
        """l_i of SPL: a lower bound on the commanded effector path that solves the task from `s`.

        Pushing tasks: the effector target must at least come within touching distance of the
        block (effector radius + the block's circumradius), then the block must at least travel
        straight to the edge of the success region, pushed by the effector.
        point2block: the target's distance to the success disc.
        """
        remaining = self.distance_to_goal(s)
        if self.family == "point2block":
            return remaining
        touch = C.EFFECTOR_RADIUS + block_mesh(shape_of(self.block)).radius
        return max(0.0, _dist(s.target_xy, s.xy(self.block)) - touch) + remaining


def inside_bounds(xy: np.ndarray) -> bool:
    """Strictly inside the reset box: where the public env keeps its task targets."""
    return RESET_X[0] < xy[0] < RESET_X[1] and RESET_Y[0] < xy[1] < RESET_Y[1]


def _separate_push_block(s: SimState) -> tuple[str, tuple[str, ...]] | None:
    """The block whose neighbours (< SEPARATE_NEIGHBOUR) are closest on average (ties: the first
    in board order), and those neighbours, nearest first."""
    d = np.hypot(*(s.block_xy[:, None, :] - s.block_xy[None, :, :]).transpose(2, 0, 1))
    best: tuple[float, int] | None = None
    for i in range(len(s.blocks)):
        near = [j for j in range(len(s.blocks)) if j != i and d[i, j] < C.SEPARATE_NEIGHBOUR]
        if near and (best is None or float(np.mean(d[i, near])) < best[0]):
            best = (float(np.mean(d[i, near])), i)
    if best is None:
        return None
    return s.blocks[best[1]], neighbours(s, s.blocks[best[1]])


def _draw(rng: np.random.Generator, family: str, s: SimState) -> Condition:
    blocks = s.blocks

    def pick(names) -> str:
        names = list(names)
        return names[int(rng.integers(len(names)))]

    block = pick(blocks)
    if family in ("block2block", "block2blockrelativelocation"):
        if len(blocks) < 2:
            raise LtdataError(f"{family} needs two blocks in play")
        other = pick(b for b in blocks if b != block)
        side = pick(C.SIDE_OFFSETS) if family == "block2blockrelativelocation" else None
        return Condition(family, block, other, side)
    if family == "block2absolutelocation":
        return Condition(family, block, where=pick(C.ABSOLUTE_LOCATIONS))
    if family == "block2relativelocation":
        return Condition(family, block, where=pick(C.DIRECTIONS), distance=pick(C.RELATIVE_MAGNITUDES))
    if family == "point2block":
        return Condition(family, block)
    raise LtdataError(f"unknown task family {family!r}")


def magnitude(cond: Condition) -> float:
    """block2relativelocation's move: 0.15 m (near) or 0.25 m (far)."""
    if cond.distance not in C.RELATIVE_MAGNITUDES:
        raise LtdataError(f"condition {cond.label()}: distance must be one of {', '.join(C.RELATIVE_MAGNITUDES)}")
    return C.RELATIVE_MAGNITUDES[cond.distance]


def _poses_well(cond: Condition, s: SimState) -> bool:
    """The public reward's test of a drawn condition on this layout."""
    a = s.xy(cond.block)
    if cond.family == "block2block":
        return _dist(a, s.xy(cond.other)) >= C.BLOCK2BLOCK_START_MIN
    if cond.family == "point2block":
        return _dist(a, s.target_xy) >= C.BLOCK2BLOCK_START_MIN
    if cond.family == "block2relativelocation":
        return inside_bounds(a + magnitude(cond) * np.asarray(C.DIRECTIONS[cond.where]))
    if cond.family == "block2blockrelativelocation":
        return inside_bounds(s.xy(cond.other) + np.asarray(C.SIDE_OFFSETS[cond.where]))
    return True


def sample_task(rng: np.random.Generator, family: str, s: SimState, condition: Condition | None = None,
                style: str = "parity") -> Task | None:
    """A task for this layout as the public reward draws it, or None when the layout cannot host
    it (the caller draws a new layout).

    block2block and point2block draw up to BLOCK2BLOCK_TRIES times for blocks >= 0.06 m apart (from
    the effector target for point2block); relative and block-to-block-relative conditions up to
    TASK_TRIES times for a target inside the reset box; separate takes the layout's push block,
    refusing a target outside the box but not a board that is already solved; block2absolutelocation
    and block2blockrelativelocation refuse a solved board. `style` picks the instruction grammar.
    """
    blocks = s.blocks
    if condition is not None and (condition.block not in blocks or (condition.other and condition.other not in blocks)):
        raise LtdataError(f"condition {condition.label()} names a block that is not in play ({', '.join(blocks)})")
    avoid: tuple[str, ...] | None = None
    if family == "separate":
        found = _separate_push_block(s)
        if found is None:
            return None
        block, avoid = found
        if condition is not None and (condition.block != block or condition.other not in avoid):
            return None
        cond = Condition(family, block, avoid[0])
        if not inside_bounds(separate_goal(s.xy(block), np.mean([s.xy(b) for b in avoid], axis=0))):
            return None
    else:
        tries = C.BLOCK2BLOCK_TRIES if family in ("block2block", "point2block") else C.TASK_TRIES
        for _ in range(1 if condition is not None else tries):
            cond = condition or _draw(rng, family, s)
            if _poses_well(cond, s):
                break
        else:
            return None
    task = bind_task(cond, s, generate(rng, style, cond.wording(blocks, avoid or ())), avoid)
    if family in ("block2absolutelocation", "block2blockrelativelocation") and task.success(s):
        return None
    return task


def separate_goal(block_xy: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """SEPARATE_DISTANCE from the avoided blocks' centroid, on the side of the pushed block."""
    return centre + C.SEPARATE_DISTANCE * _unit(np.asarray(block_xy, float) - centre)


def bind_task(cond: Condition, s: SimState, instruction: str, avoid: tuple[str, ...] | None = None) -> Task:
    """Fix a condition to the state it starts from (start positions, relative target, avoid set).

    Used at reset and by the play collector, which starts sub-behaviours mid-episode. separate's
    avoid set defaults to the block's neighbours (< SEPARATE_NEIGHBOUR), nearest first.
    """
    start = {b: s.xy(b).copy() for b in s.blocks}
    target = None
    if cond.family == "block2relativelocation":
        target = start[cond.block] + magnitude(cond) * np.asarray(C.DIRECTIONS[cond.where])
    if cond.family == "separate" and avoid is None:
        avoid = neighbours(s, cond.block)
    return Task(cond, instruction, start, target, avoid or ())


def neighbours(s: SimState, block: str) -> tuple[str, ...]:
    """The blocks within SEPARATE_NEIGHBOUR of `block`, nearest first (separate's avoid set)."""
    d = {b: _dist(s.xy(block), s.xy(b)) for b in s.blocks if b != block}
    return tuple(sorted((b for b in d if d[b] < C.SEPARATE_NEIGHBOUR), key=d.get))
