"""Success rules on hand-placed states, SPL's l_i, condition counts and the instruction generator."""

from __future__ import annotations

import numpy as np
import pytest

from ltdata.errors import LtdataError
from ltdata.sim import constants as C
from ltdata.sim.blocks import SHAPES, block_mesh
from ltdata.sim.instructions import decode_instruction, encode_instruction, generate, phrasings
from ltdata.sim.state import SimState
from ltdata.sim.tasks import Condition, Task, conditions, sample_task, side_points

A, B, N = "red_moon", "blue_cube", "green_star"


def state(positions: dict[str, tuple[float, float]], target=(0.5, 0.0)) -> SimState:
    names = tuple(positions)
    xy = np.array([positions[n] for n in names], float)
    return SimState(names, xy, np.zeros(len(names)), np.array(target, float), np.array(target, float))


def task(cond: Condition, start: SimState, target_xy=None, avoid=()) -> Task:
    return Task(cond, "x", {b: start.xy(b).copy() for b in start.blocks}, target_xy, avoid)


def test_block2block_threshold_and_symmetry():
    t = task(Condition("block2block", A, B), state({A: (0.3, 0.0), B: (0.3, 0.2)}))
    assert t.success(state({A: (0.3, 0.0), B: (0.3, 0.05 - 1e-4)}))
    assert not t.success(state({A: (0.3, 0.0), B: (0.3, 0.05 + 1e-4)}))
    # B moved to A counts too.
    assert t.success(state({A: (0.3, 0.2), B: (0.3, 0.2 + 0.049)}))


@pytest.mark.parametrize("where", list(C.ABSOLUTE_LOCATIONS))
def test_block2absolutelocation_radius(where):
    loc = np.array(C.ABSOLUTE_LOCATIONS[where])
    r = C.ABSOLUTE_CENTER_SUCCESS if where == "center" else C.ABSOLUTE_SUCCESS
    t = task(Condition("block2absolutelocation", A, where=where), state({A: (0.3, 0.0)}))
    assert t.success(state({A: tuple(loc + [r - 1e-4, 0])}))
    assert not t.success(state({A: tuple(loc + [0, r + 1e-4])}))


def test_block2relativelocation_target_fixed_at_reset():
    start = state({A: (0.4, 0.1)})
    target = start.xy(A) + C.RELATIVE_MAGNITUDES["near"] * np.array(C.DIRECTIONS["up_left"])
    t = task(Condition("block2relativelocation", A, where="up_left", distance="near"), start, target_xy=target)
    assert t.success(state({A: tuple(target + [0.0999, 0])}))
    assert not t.success(state({A: tuple(target + [0, 0.1001])}))
    assert not t.success(start)


def test_block2blockrelativelocation_points_and_drag():
    start = state({A: (0.45, 0.0), B: (0.3, 0.0)})
    t = task(Condition("block2blockrelativelocation", A, B, "left"), start)
    pts = side_points(start.xy(B), "left")
    assert np.allclose(pts[0], (0.3, -0.04)) and np.allclose(pts[-1], (0.3, -0.088))
    assert t.success(state({A: (0.3 + 0.0399, -0.06), B: (0.3, 0.0)}))
    assert not t.success(state({A: (0.3 + 0.0401, -0.06), B: (0.3, 0.0)}))
    # The points follow B's current position ...
    assert t.success(state({A: (0.34, -0.06), B: (0.34, 0.0)}))
    # ... but B may not be dragged more than 0.05 from its reset position.
    assert not t.success(state({A: (0.3511, -0.06), B: (0.3511, 0.0)}))
    # Diagonal offsets are (+-0.04, +-0.04), not normalised.
    assert np.allclose(side_points(np.zeros(2), "bottom_right")[-1], (0.044, 0.044))


def test_separate_annulus_from_reset_neighbours():
    start = state({A: (0.3, 0.0), B: (0.3, 0.06), N: (0.5, 0.2)})
    t = sample_task(np.random.default_rng(0), "separate", start)
    assert t is not None and t.avoid and N not in t.avoid
    push = t.block
    other = t.avoid[0]
    c = start.xy(other)
    for r, ok in ((0.0751, True), (0.1249, True), (0.0749, False), (0.1251, False)):
        pos = {push: (c[0] + r, c[1]), other: tuple(c), N: (0.5, 0.2)}
        assert t.success(state(pos)) is ok, r


def test_point2block_uses_commanded_target():
    t = task(Condition("point2block", A), state({A: (0.3, 0.0)}))
    assert t.success(state({A: (0.3, 0.0)}, target=(0.3, 0.0499)))
    assert not t.success(state({A: (0.3, 0.0)}, target=(0.3, 0.0501)))


def test_shortest_path_hand_cases():
    r_touch = C.EFFECTOR_RADIUS + block_mesh("moon").radius
    # Effector 0.3 m from the block, block 0.3 m from the absolute target (radius 0.115).
    s = state({A: (0.35, 0.0)}, target=(0.35, 0.3))
    t = task(Condition("block2absolutelocation", A, where="bottom"), s)
    expected = (0.3 - r_touch) + (0.575 - 0.35 - C.ABSOLUTE_SUCCESS)
    assert t.shortest_path(s) == pytest.approx(expected)
    # point2block: only the target's distance to the 0.05 disc.
    t2 = task(Condition("point2block", A), s)
    assert t2.shortest_path(s) == pytest.approx(0.3 - 0.05)
    # Touching already: l is only the block's travel.
    s3 = state({A: (0.35, 0.0)}, target=(0.36, 0.0))
    assert t.shortest_path(s3) == pytest.approx(0.575 - 0.35 - C.ABSOLUTE_SUCCESS)


def test_already_solved_task_is_refused():
    s = state({A: (0.35, 0.0), B: (0.5, 0.2)})
    rng = np.random.default_rng(0)
    assert sample_task(rng, "block2absolutelocation", s, Condition("block2absolutelocation", A, where="center")) is None
    assert sample_task(rng, "block2block", s, Condition("block2block", A, B)) is not None
    near = state({A: (0.35, 0.0), B: (0.35, 0.059)})
    assert sample_task(rng, "block2block", near, Condition("block2block", A, B)) is None
    # A on the bottom side of B already (and B + offset inside the bounds): refused.
    side = state({A: (0.38, 0.0), B: (0.3, 0.0)})
    bottom = Condition("block2blockrelativelocation", A, B, "bottom")
    assert sample_task(rng, "block2blockrelativelocation", side, bottom) is None


def test_paper_condition_counts():
    by_family = {}
    for c in conditions():
        by_family[c.family] = by_family.get(c.family, 0) + 1
    assert by_family == {"block2block": 56, "block2absolutelocation": 72, "block2relativelocation": 64,
                         "block2blockrelativelocation": 448, "separate": 56}
    assert len(set(conditions())) == 696
    with_far = conditions(families=("block2relativelocation",), far=True)
    assert len(with_far) == 128 and {c.distance for c in with_far} == {"near", "far"}
    with pytest.raises(LtdataError):
        conditions(families=("nope",))


@pytest.mark.parametrize("style", ["parity", "ltdata"])
def test_instruction_coverage_and_encoding(style):
    rng = np.random.default_rng(0)
    board = C.BLOCK_SETS["BLOCK_8"]
    for c in conditions() + conditions(families=("point2block",)):
        avoid = (c.other,) if c.family == "separate" else ()
        options = phrasings(style, c.wording(board, avoid))
        assert len(options) >= 2
        assert generate(rng, style, c.wording(board, avoid)) in options
    # Every synonym of a set shows up somewhere.
    texts = set(phrasings(style, Condition("block2absolutelocation", A, where="top_left").wording(board)))
    words = ("push the", "slide the", "put the", "upper left corner")
    words += ("towards the", "crescent") if style == "ltdata" else ()
    for word in words:
        assert any(word in t for t in texts), word
    code = encode_instruction("push the red moon")
    assert code.dtype == np.int32 and code.shape == (512,) and decode_instruction(code) == "push the red moon"
    with pytest.raises(LtdataError):
        encode_instruction("x" * 513)


@pytest.mark.parametrize("shape", SHAPES)
def test_block_geometry(shape):
    mesh = block_mesh(shape)
    assert 0.04 <= 2 * mesh.radius <= 0.06
    verts, idx, normals = (np.array(a) for a in mesh.visual)
    assert len(verts) == len(normals) and idx.max() < len(verts) and len(idx) % 3 == 0
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    # Closed and consistently wound: the signed volume is the prism's (area x height, bevels aside).
    tri = verts[idx.reshape(-1, 3)]
    volume = np.sum(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))) / 6
    x, y = mesh.outline[:, 0], mesh.outline[:, 1]
    area = 0.5 * (np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert 0.85 * area * C.BLOCK_HEIGHT < volume <= area * C.BLOCK_HEIGHT
    assert np.all(verts[:, 2] >= 0) and np.isclose(verts[:, 2].max(), C.BLOCK_HEIGHT)


def test_ltdata_grammar_reads_back_and_sides_are_prepositions():
    from ltdata.sim.instructions import parse_instruction, wordings

    board = C.BLOCK_SETS["BLOCK_8"]
    for w in wordings(board, ("block2blockrelativelocation", "block2relativelocation")):
        for text in phrasings("ltdata", w):
            assert "to the above" not in text and "to the below" not in text and "the the" not in text
            (r,) = parse_instruction(text, board, "ltdata")
            fields = ("family", "block", "other", "where", "distance")
            assert [getattr(r, f) for f in fields] == [getattr(w, f) for f in fields]
