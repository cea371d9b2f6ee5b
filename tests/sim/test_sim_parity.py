"""Parity with the public Language-Table benchmark (no public checkout needed): near and far
relative moves, bounds redraws, separate on a solved board, the public instruction grammar read
back to its task, and the public looks (board grey, blocks' colours) in ltdata's renders."""

from __future__ import annotations

import numpy as np
import pytest

from ltdata.sim import constants as C
from ltdata.sim.env import make_env
from ltdata.sim.grammar import parity_names
from ltdata.sim.instructions import parse_instruction, phrasings, wordings
from ltdata.sim.state import SimState
from ltdata.sim.tasks import Condition, inside_bounds, sample_task

BOARD = C.BLOCK_SETS["BLOCK_8"]


def state(positions: dict[str, tuple[float, float]], target=(0.5, 0.2)) -> SimState:
    names = tuple(positions)
    return SimState(names, np.array([positions[n] for n in names], float), np.zeros(len(names)),
                    np.array(target, float), np.array(target, float))


def random_boards(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield rng, state(dict(zip(BOARD, rng.uniform([0.23, -0.2248], [0.52, 0.2248], (8, 2)))))


def test_far_relative_tasks_sampled_and_graded_at_025():
    far = []
    for rng, s in random_boards(150):
        t = sample_task(rng, "block2relativelocation", s)
        c = t.condition
        direction = np.array(C.DIRECTIONS[c.where])
        m = C.RELATIVE_MAGNITUDES[c.distance]
        np.testing.assert_allclose(t.target_xy, s.xy(c.block) + m * direction)
        far.append(c.distance == "far")
        # Graded against its own target: strictly within 0.1 of it.
        moved = dict(zip(s.blocks, s.block_xy))
        moved[c.block] = tuple(t.target_xy + [0.0999, 0.0])
        assert t.success(state(moved))
        if c.distance == "far":
            moved[c.block] = tuple(s.xy(c.block) + 0.14 * direction)  # a near move falls 0.11 short of it
            assert not t.success(state(moved))
        # The condition carries the magnitude into the words: far moves say no "slightly".
        reading = parse_instruction(t.instruction, BOARD)
        assert [(r.block, r.where, r.distance) for r in reading] == [(c.block, c.where, c.distance)]
    # Near and far are drawn with equal odds, far targets leave the bounds more often.
    assert 0.2 < np.mean(far) < 0.5


def test_targets_are_redrawn_inside_the_public_bounds():
    for rng, s in random_boards(200, seed=1):
        for fam in ("block2relativelocation", "block2blockrelativelocation"):
            t = sample_task(rng, fam, s)
            if t is None:
                continue
            goal = t.target_xy if fam == "block2relativelocation" else \
                s.xy(t.condition.other) + np.array(C.SIDE_OFFSETS[t.condition.where])
            assert inside_bounds(goal)
    rng = np.random.default_rng(0)
    # A block pushed off the board has no move that ends inside the bounds: the layout is refused.
    outside = state({"red_moon": (0.6, 0.55)})
    assert sample_task(rng, "block2relativelocation", outside) is None
    assert sample_task(rng, "block2relativelocation", outside,
                       Condition("block2relativelocation", "red_moon", where="down", distance="near")) is None
    # A given condition whose target leaves the bounds is refused, one inside is posed.
    edge = state({"red_moon": (0.25, 0.0), "blue_cube": (0.45, 0.1)})
    assert sample_task(rng, "block2relativelocation", edge,
                       Condition("block2relativelocation", "red_moon", where="up", distance="near")) is None
    assert sample_task(rng, "block2relativelocation", edge,
                       Condition("block2relativelocation", "red_moon", where="down", distance="far")) is not None
    # block2blockrelativelocation: the anchor at the corner; only sides pointing inwards are drawn.
    corner = state({"red_moon": (0.45, 0.1), "blue_cube": (0.24, -0.215)})
    sides = {sample_task(rng, "block2blockrelativelocation", corner).condition for _ in range(60)}
    assert {c.where for c in sides if c.other == "blue_cube"} <= {"bottom", "right", "bottom_right"}
    # separate: a pair at the edge whose push target falls outside the bounds is refused.
    pair = state({"red_moon": (0.27, 0.21), "blue_cube": (0.27, 0.15)})
    assert sample_task(rng, "separate", pair) is None


def test_separate_accepts_a_board_already_solved():
    s = state({"red_moon": (0.35, 0.0), "blue_cube": (0.35, 0.078), "green_star": (0.5, -0.2)})
    t = sample_task(np.random.default_rng(0), "separate", s)
    assert t is not None and t.block == "red_moon" and t.avoid == ("blue_cube",)
    assert t.success(s)  # 0.075 < 0.078 < 0.125 from the centroid of its neighbours


@pytest.mark.parametrize("block_set", ["BLOCK_4", "BLOCK_8"])
def test_every_parity_instruction_reads_back_to_its_task(block_set):
    board = C.BLOCK_SETS[block_set]
    count = 0
    for w in wordings(board):
        for sentence in phrasings("parity", w):
            readings = parse_instruction(sentence, board)
            assert len(readings) == 1, sentence
            r = readings[0]
            assert (r.family, r.block) == (w.family, w.block), sentence
            if w.family == "separate":
                assert w.avoid[: len(r.avoid)] == r.avoid and len(r.avoid) in (0, len(w.avoid)), sentence
            else:
                assert (r.other, r.where, r.distance) == (w.other, w.where, w.distance), sentence
            count += 1
    assert count > 30000


def test_public_block_names():
    four, eight = C.BLOCK_SETS["BLOCK_4"], C.BLOCK_SETS["BLOCK_8"]
    assert parity_names("red_moon", four) == ("red block", "moon", "red moon")
    assert parity_names("red_moon", eight) == ("red moon",)  # two reds and two moons: full names only
    texts = phrasings("parity", Condition("separate", "red_moon", "blue_cube").wording(
        four, ("blue_cube", "green_star", "yellow_pentagon")))
    assert "separate the moon from the blue block, star, and yellow pentagon" in texts
    assert "pull the red block apart from the clump" in texts


def test_reset_poses_public_tasks_with_public_words():
    env = make_env(render_mode="fast", family="block2blockrelativelocation")
    env.reset(seed=3)
    s, t = env.state(), env.task
    assert inside_bounds(s.xy(t.condition.other) + np.array(C.SIDE_OFFSETS[t.condition.where]))
    (r,) = parse_instruction(env.instruction, s.blocks)
    assert (r.family, r.block, r.other, r.where) == (t.family, t.block, t.condition.other, t.condition.where)
    # A far move posed on this very board is graded 0.25 m out.
    far = Condition("block2relativelocation", t.block, where="left", distance="far")
    env.reset(options={"layout": env.layout(), "condition": far})
    np.testing.assert_allclose(env.task.target_xy, s.xy(t.block) + [0.0, -0.25])
    # Looks: the board renders dark grey (0.2), blocks in their colours.
    img = env.render_rgb().astype(int)
    board = img[150:175, 100:220].reshape(-1, 3)
    grey = board[np.all(np.abs(board - board[:, :1]) < 3, axis=1)]
    assert len(grey) > 0.5 * len(board) and 40 <= np.median(grey) <= 55
    env.close()
