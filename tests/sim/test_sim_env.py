"""The simulator: observations, actions and the target clip, determinism, substep access, block sets,
layouts and the fast renderer."""

from __future__ import annotations

import numpy as np
import pytest

from ltdata.errors import LtdataError
from ltdata.schema import EFFECTOR, EFFECTOR_TARGET, SIM_INSTRUCTION, SIM_RGB
from ltdata.sim import constants as C
from ltdata.sim.env import EnvConfig, LanguageTableEnv, make_env
from ltdata.sim.instructions import decode_instruction
from ltdata.sim.render import ReferenceRenderer
from ltdata.workspace import RESET_X, RESET_Y, TARGET_X, TARGET_Y


@pytest.fixture(scope="module")
def env():
    e = make_env(render_mode="none", family="block2block")
    yield e
    e.close()


def test_observation_shapes_and_dtypes():
    e = make_env(render_mode="fast")
    obs, info = e.reset(seed=3)
    assert obs[SIM_RGB].shape == (180, 320, 3) and obs[SIM_RGB].dtype == np.uint8
    assert obs[EFFECTOR.sim].shape == (2,) and obs[EFFECTOR.sim].dtype == np.float32
    assert obs[EFFECTOR_TARGET.sim].dtype == np.float32
    assert obs[SIM_INSTRUCTION].shape == (512,) and obs[SIM_INSTRUCTION].dtype == np.int32
    assert decode_instruction(obs[SIM_INSTRUCTION]) == info["instruction"] != ""
    assert e.observation_space.contains(obs)
    big = e.render()
    assert big.shape == (360, 640, 3)
    e.close()


def test_reset_rules(env):
    for seed in range(4):
        env.reset(seed=seed)
        s = env.state()
        assert len(s.blocks) == 8 and s.vector().shape == (26,)
        lo, hi = np.array([RESET_X[0], RESET_Y[0]]), np.array([RESET_X[1], RESET_Y[1]])
        assert np.all(s.target_xy >= lo) and np.all(s.target_xy <= hi)
        # Dropped > 0.0175 m apart, then pushed apart by physics: blocks touch but never overlap.
        d = np.hypot(*(s.block_xy[:, None] - s.block_xy[None]).transpose(2, 0, 1))
        assert d[~np.eye(8, dtype=bool)].min() > 0.025
        assert np.all(np.abs(env.layout().block_pose[:, 2]) < 0.002)  # all standing on the board
        assert np.hypot(*(s.block_xy - s.target_xy).T).min() > C.MIN_EFFECTOR_CLEARANCE - 0.01
        # The arm has reached its start.
        assert np.hypot(*(s.effector_xy - s.target_xy)) < 0.01


def test_actions_move_the_commanded_target_clipped_to_the_board():
    for mode, first in (("parity", [0.15, -0.15]), ("ltdata", [0.1, -0.1])):
        e = make_env(render_mode="none", family="block2block", mode=mode)
        e.reset(seed=1)
        t0 = e.state().target_xy
        e.step(np.array([0.15, -0.15]))  # parity: as given (the public env clips only the target); ltdata: to +-0.1
        t1 = e.state().target_xy
        assert np.allclose(t1 - t0, first) or np.any(t1 == [TARGET_X[1], TARGET_Y[0]]), mode
        for _ in range(8):
            e.step(np.array([0.1, 0.1]))
        t = e.state().target_xy
        assert t[0] == TARGET_X[1] and t[1] == TARGET_Y[1]
        # The measured effector follows the commanded target within a step (IK as the public env).
        e.step(np.zeros(2))
        assert np.hypot(*(e.state().effector_xy - t)) < 0.015
        e.close()


def test_deterministic_and_history_free():
    a = make_env(render_mode="none", family="block2relativelocation")
    b = make_env(render_mode="none", family="block2relativelocation")
    rng = np.random.default_rng(5)
    actions = rng.uniform(-0.05, 0.05, (15, 2))
    a.reset(seed=11)
    for act in actions[:7]:
        a.step(act)
    trajectories = []
    for e in (a, b):  # `a` has history, `b` is fresh
        e.reset(seed=42)
        for act in actions:
            e.step(act)
        s = e.state()
        trajectories.append((e.instruction, s.block_xy.copy(), s.block_yaw.copy(), s.effector_xy.copy()))
    assert trajectories[0][0] == trajectories[1][0]
    for x, y in zip(trajectories[0][1:], trajectories[1][1:]):
        np.testing.assert_array_equal(x, y)
    a.close()
    b.close()


def test_substep_callback_and_rates():
    for rate, n in ((10.0, 24), (5.0, 48)):
        e = make_env(render_mode="none", control_rate_hz=rate)
        e.reset(seed=0)
        times = []
        e.step(np.array([0.02, 0.0]), on_substep=lambda env, seen=times: seen.append(env.time_s))
        assert len(times) == n and times[-1] == pytest.approx(n / 240.0)
        e.close()
    with pytest.raises(LtdataError, match="control rate"):
        LanguageTableEnv(EnvConfig(control_rate_hz=7.0))


def test_block_sets():
    for name, k in (("BLOCK_4", 4), ("REAL_8", 8), ("RANDOM_5", 5)):
        e = make_env(render_mode="none", block_set=name, family="point2block")
        e.reset(seed=0)
        first = e.blocks
        assert len(first) == k
        if name == "REAL_8":
            assert set(first) == set(C.BLOCK_SETS["REAL_8"])
        if name == "RANDOM_5":
            seen = {e.reset(seed=s)[1]["condition"] and e.blocks for s in range(4)}
            assert len(seen) > 1 and all(set(b) <= set(C.BLOCKS_16) for b in seen)
        e.close()
    with pytest.raises(LtdataError, match="block set"):
        make_env(block_set="BLOCK_9")


def test_fast_render_matches_reference():
    e = make_env(render_mode="fast", family="block2block")
    ref = ReferenceRenderer(e._client, {}, (180, 320))
    rng = np.random.default_rng(0)
    e.reset(seed=2)
    scores = []
    for _ in range(6):
        obs = e.step(rng.uniform(-0.05, 0.05, 2))[0]
        mse = np.mean((obs[SIM_RGB].astype(float) - ref.render().astype(float)) ** 2)
        scores.append(99.0 if mse == 0 else 10 * np.log10(255**2 / mse))
    assert min(scores) >= 30 and np.median(scores) >= 35
    e.close()


def test_layout_round_trip_and_rewards():
    a = make_env(render_mode="fast", family="block2absolutelocation")
    a.reset(seed=4)
    for act in np.random.default_rng(1).uniform(-0.03, 0.03, (3, 2)):
        a.step(act)
    layout, frame = a.layout(), a.render_rgb()
    b = make_env(render_mode="fast", family=None)
    b.reset(options={"layout": layout})
    sa, sb = a.state(), b.state()
    np.testing.assert_allclose(sb.block_xy, sa.block_xy, atol=1e-9)
    np.testing.assert_allclose(sb.target_xy, sa.target_xy, atol=1e-12)
    np.testing.assert_allclose(b.joint_positions(), a.joint_positions(), atol=1e-9)
    assert np.mean(np.abs(b.render_rgb().astype(int) - frame.astype(int))) < 0.5
    # Posing a condition on the given layout, and the public reward scale.
    cond = a.task.condition
    b.reset(options={"layout": layout, "condition": cond})
    assert b.task.condition == cond and b.instruction
    where = np.array(C.ABSOLUTE_LOCATIONS[cond.where])
    pose = layout.block_pose.copy()
    pose[layout.blocks.index(cond.block), :2] = where  # the block already at its goal
    from ltdata.sim.state import Layout
    b.reset(options={"layout": Layout(layout.blocks, pose, layout.target_xy, layout.joints), "condition": cond})
    assert b.step(np.zeros(2))[1:3] == (100.0, True)
    c = make_env(render_mode="none", family=None, mode="ltdata", delay_reward_steps=2)
    c.reset(options={"layout": Layout(layout.blocks, pose, layout.target_xy, layout.joints), "condition": cond})
    assert [c.step(np.zeros(2))[1] for _ in range(3)] == [0.0, 0.0, 1.0]
    for e in (a, b, c):
        e.close()


def test_camera_convention():
    """Image "up" is -x (towards the robot base) and image "left" is -y."""
    from ltdata.sim.render import camera

    cam = camera()
    px, front = cam.to_pixels(np.array([[0.35, 0.0, 0.0], [0.25, 0.0, 0.0], [0.35, -0.1, 0.0]]))
    assert front.all()
    assert px[1, 1] < px[0, 1]  # smaller x -> higher in the image
    assert px[2, 0] < px[0, 0]  # smaller y -> further left
