"""The public Language-Table side of `benchmarks/sim_parity.py`, run with the public env's own venv.

It imports only numpy and the public `language_table` package (never ltdata), and answers one
JSON request per stdin line with one JSON line on the protocol stream. C code inside PyBullet prints
to fd 1, so the protocol gets a private copy of stdout and fd 1 is pointed at stderr. A protocol
worker, not a benchmark (hence the leading underscore, as `_common.py`): the summary JSON line with
`met` is sim_parity.py's.

Requests ({"cmd": ...}):
- "init": family, block_mode, seed, render -> builds the env (rendering off replaces the camera
  image with zeros: nothing the physics, rewards or the oracle read depends on it).
- "reset": -> the layout (block poses, arm joints, effector pose, target), the task and the image.
- "step": action -> effector, target, reward, done (and the image when rendering).
- "oracle": episodes, max_steps -> the public eval loop (eval/main.py) with the public RRT oracle.
- "instructions": family, block_mode -> every instruction the family's sampler can produce, per
  condition, found by exhausting the sampler's random choices.
"""

from __future__ import annotations

import base64
import itertools
import json
import os
import sys

import numpy as np

FAMILIES = {
    "block2block": ("block2block", "BlockToBlockReward"),
    "block2absolutelocation": ("block2absolutelocation", "BlockToAbsoluteLocationReward"),
    "block2relativelocation": ("block2relativelocation", "BlockToRelativeLocationReward"),
    "block2blockrelativelocation": ("block2block_relative_location", "BlockToBlockRelativeLocationReward"),
    "separate": ("separate_blocks", "SeparateBlocksReward"),
    "point2block": ("point2block", "PointToBlockReward"),
}
# Public direction names -> ltdata's (board convention: up = -x, left = -y).
DIRECTIONS = {"up": "up", "down": "down", "left": "left", "right": "right", "diagonal_up_left": "up_left",
              "diagonal_up_right": "up_right", "diagonal_down_left": "down_left", "diagonal_down_right": "down_right"}
SIDES = {"up": "top", "down": "bottom", "left": "left", "right": "right", "diagonal_up_left": "top_left",
         "diagonal_up_right": "top_right", "diagonal_down_left": "bottom_left", "diagonal_down_right": "bottom_right"}


def reward_class(family: str):
    import importlib

    module, name = FAMILIES[family]
    return getattr(importlib.import_module(f"language_table.environments.rewards.{module}"), name)


class Worker:
    def __init__(self) -> None:
        self.env = None
        self.family = None

    def init(self, family: str, block_mode: str = "BLOCK_8", seed: int = 0, render: bool = True) -> dict:
        from language_table.environments import blocks, language_table

        self.family = family
        self.env = language_table.LanguageTable(block_mode=blocks.LanguageTableBlockVariants[block_mode],
                                                reward_factory=reward_class(family), seed=seed)
        if not render:
            blank = np.zeros((180, 320, 3), np.uint8)
            self.env._render_camera = lambda image_size, return_seg_mask=False: blank
        return {"ok": True}

    def _layout(self) -> dict:
        env = self.env
        p = env.pybullet_client
        names = list(env._blocks_on_table)
        poses = []
        for b in names:
            pos, orn = p.getBasePositionAndOrientation(env._block_to_pybullet_id[b])
            poses.append(list(pos) + list(orn))
        arm = env._robot.xarm
        joints = [s[0] for s in p.getJointStates(arm, list(env._robot._joint_indices))]
        ee = env._robot.end_effector
        ee_pos, ee_orn = p.getBasePositionAndOrientation(ee)
        return {"blocks": names, "block_pose": poses, "joints": joints, "effector_pose": list(ee_pos) + list(ee_orn),
                "target": [float(v) for v in env._target_effector_pose.translation[:2]]}

    def _task(self) -> dict:
        env, r = self.env, self.env._reward_calculator
        info = env._task_info
        task = {"family": self.family, "instruction": env._instruction_str}
        if self.family == "block2block":
            task.update(block=info.block1, other=info.block2)
        elif self.family == "block2absolutelocation":
            task.update(block=info.block, where=info.location)
        elif self.family == "block2relativelocation":
            start = np.array(p_xy(env, info.block))
            magnitude = float(np.linalg.norm(np.asarray(info.target_translation) - start))
            task.update(block=info.block, where=DIRECTIONS[info.location], magnitude=magnitude,
                        target=[float(v) for v in info.target_translation])
        elif self.family == "block2blockrelativelocation":
            task.update(block=info.block, other=info.target_block, where=SIDES[info.direction],
                        target=[float(v) for v in info.target_translation])
        elif self.family == "separate":
            task.update(block=info.block, avoid=list(info.avoid_blocks),
                        target=[float(v) for v in info.target_translation])
        elif self.family == "point2block":
            task.update(block=info.block_target)
        task["solved"] = bool(r.reward(env._compute_state(request_task_update=False))[1])
        return task

    def reset(self, image: bool = True) -> dict:
        obs = self.env.reset()
        out = {"layout": self._layout(), "task": self._task(), "effector": obs["effector_translation"].tolist()}
        if image:
            out["rgb"] = encode(obs["rgb"])
        return out

    def drop(self, xy: list[list[float]], yaw: list[float], substeps: int = 200) -> dict:
        """Blocks in play put at these centres and yaws (as the reset does), then settled."""
        env = self.env
        p = env.pybullet_client
        for b, (x, y), a in zip(env._blocks_on_table, xy, yaw):
            upright = p.getQuaternionFromEuler([np.pi / 2, 0, a])
            p.resetBasePositionAndOrientation(env._block_to_pybullet_id[b], [x, y, 0.0], upright)
        for _ in range(substeps):
            p.stepSimulation()
        return {"layout": self._layout()}

    def step(self, action: list[float], image: bool = False) -> dict:
        obs, reward, done, _ = self.env.step(np.asarray(action, np.float64))
        out = {"effector": obs["effector_translation"].tolist(), "target": obs["effector_target_translation"].tolist(),
               "reward": float(reward), "done": bool(done)}
        if image:
            out["rgb"] = encode(obs["rgb"])
        return out

    def oracle(self, episodes: int, max_steps: int = 200) -> dict:
        """The public eval loop (eval/main.py) with the RRT push oracle as the policy."""
        from language_table.environments.oracles import push_oracle_rrt_slowdown
        from tf_agents.environments import gym_wrapper

        env = gym_wrapper.GymWrapper(self.env)
        # The released oracle asks its env for the control rate, which the released env lacks.
        env.get_control_frequency = lambda: self.env._control_frequency
        results = []
        for _ in range(episodes):
            oracle = push_oracle_rrt_slowdown.ObstacleOrientedPushOracleBoard2dRRT(env, use_ee_planner=True)
            replans = 0
            while True:
                ts = env.reset()
                if oracle.get_plan(env.compute_state()):
                    break
                replans += 1
            steps = 0
            while not ts.is_last():
                ts = env.step(oracle.action(ts, ()).action)
                steps += 1
                if steps > max_steps:
                    break
            results.append({"success": bool(self.env.succeeded), "steps": steps, "resets_for_plan": replans,
                            "instruction": self.env._instruction_str})
        return {"episodes": results}

    def instructions(self, family: str, block_mode: str = "BLOCK_8") -> dict:
        from language_table.environments import blocks

        board = list(blocks.get_block_set(blocks.LanguageTableBlockVariants[block_mode]))
        reward = reward_class(family)(goal_reward=100.0, rng=None, delay_reward_steps=0,
                                      block_mode=blocks.LanguageTableBlockVariants[block_mode])
        table = {}
        for key, call in conditions(family, board, reward):
            table[key] = sorted(exhaust(reward, call))
        return {"board": board, "conditions": table}


def p_xy(env, block: str) -> list[float]:
    return list(env.pybullet_client.getBasePositionAndOrientation(env._block_to_pybullet_id[block])[0][:2])


def conditions(family: str, board: list[str], reward):
    """(condition key, call of the sampler) for every condition of the family on this board."""
    from language_table.environments.rewards import block2relativelocation as rel

    pairs = list(itertools.permutations(board, 2))
    if family == "block2block":
        for a, b in pairs:
            yield f"{a}|{b}", lambda a=a, b=b: reward._sample_instruction(a, b, board)
    elif family == "block2absolutelocation":
        from language_table.environments.rewards.block2absolutelocation import ABSOLUTE_LOCATIONS

        for a in board:
            for w in ABSOLUTE_LOCATIONS:
                yield f"{a}|{w}", lambda a=a, w=w: reward._sample_instruction(a, board, w)
    elif family == "block2relativelocation":
        for a in board:
            for d in rel.DIRECTIONS:
                for mode in rel.MAGNITUDES:
                    yield (f"{a}|{DIRECTIONS[d]}|{mode}",
                           lambda a=a, d=d, m=mode: reward._sample_instruction(a, m, d, board))
    elif family == "block2blockrelativelocation":
        from language_table.environments.rewards.block2block_relative_location import DIRECTIONS as SIDE_DIRS

        for a, b in pairs:
            for d in SIDE_DIRS:
                yield f"{a}|{b}|{SIDES[d]}", lambda a=a, b=b, d=d: reward._sample_instruction(a, b, d, board)
    elif family == "separate":
        # The phrase depends on how many blocks are avoided (1-3 named, 4 and more: a group word).
        for a in board:
            others = [b for b in board if b != a]
            for k in range(1, min(4, len(others)) + 1):
                for avoid in itertools.permutations(others, k):
                    if k == 4 and avoid != tuple(others[:4]):
                        continue
                    yield f"{a}|{','.join(avoid)}", lambda a=a, v=list(avoid): reward._sample_instruction(a, v, board)
    elif family == "point2block":
        for a in board:
            yield a, lambda a=a: reward._sample_instruction(a, board)


def exhaust(reward, call) -> set[str]:
    """Every string `call` can return, by ltdata's choice walker (sim/choices.py, loaded by path: it
    is standard library only). The separate sampler draws from numpy's global generator, so that
    is scripted for the walk too."""
    saved = np.random.choice

    def run(chooser):
        reward._rng = chooser
        np.random.choice = chooser.choice
        return call()

    try:
        return _choices().exhaust(run)
    finally:
        np.random.choice = saved


def _choices():
    import importlib.util

    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "ltdata", "sim", "choices.py")
    spec = importlib.util.spec_from_file_location("ltdata_sim_choices", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def encode(rgb: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(rgb, np.uint8).tobytes()).decode()


def main() -> None:
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # PyBullet's C prints land on stderr, not in the protocol
    sys.stdout = sys.stderr
    worker = Worker()
    for line in sys.stdin:
        if not line.strip():
            continue
        req = json.loads(line)
        cmd = req.pop("cmd")
        try:
            reply = getattr(worker, cmd)(**req)
        except Exception as exc:  # reported to the driver, which fails with the message
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        proto.write(json.dumps(reply) + "\n")


if __name__ == "__main__":
    main()
