"""A small LeRobot v3.0 dataset written with stock lerobot's own writer, for tests, benchmarks and demos.

It is learnable on purpose: a bright square drifts over a dark board and the action pushes the
effector towards a goal that the instruction names, so an overfit falls fast and an instruction
switch changes the action. Features are named as ltdata publishes them (ltdata/schema.py).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..extras import require_extra
from ..schema import ACTION, EFFECTOR, EFFECTOR_TARGET, LEROBOT_TASK, lerobot_image_key

GOALS = {"move to the left side": (0.0, -1.0), "move to the right side": (0.0, 1.0),
         "move to the top": (-1.0, 0.0), "move to the bottom": (1.0, 0.0)}


@dataclass
class ToySpec:
    episodes: int = 4
    min_steps: int = 8
    max_steps: int = 16
    height: int = 45
    width: int = 80
    fps: int = 5
    camera: str = "main"
    seed: int = 0


def _render(pos: np.ndarray, spec: ToySpec) -> np.ndarray:
    """Dark board with a bright square at pos in [-1, 1]^2 (row, column)."""
    img = np.full((spec.height, spec.width, 3), 40, dtype=np.uint8)
    img[:, :, 1] = 70
    r = int((pos[0] + 1) / 2 * (spec.height - 1))
    c = int((pos[1] + 1) / 2 * (spec.width - 1))
    s = max(2, spec.height // 8)
    img[max(r - s, 0):r + s + 1, max(c - s, 0):c + s + 1] = (230, 200, 60)
    return img


def write_toy_dataset(root: str | Path, spec: ToySpec | None = None) -> Path:
    """Write the dataset at `root` (must not exist) and return it."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    LeRobotDataset = require_extra("lerobot.datasets.lerobot_dataset", "lerobot", "the toy dataset").LeRobotDataset

    spec = spec or ToySpec()
    rng = np.random.default_rng(spec.seed)
    vec = lambda f: {"dtype": "float32", "shape": f.shape, "names": list(f.names)}  # noqa: E731
    features = {
        lerobot_image_key(spec.camera): {"dtype": "video", "shape": (spec.height, spec.width, 3),
                                         "names": ["height", "width", "channels"]},
        EFFECTOR.lerobot: vec(EFFECTOR),
        EFFECTOR_TARGET.lerobot: vec(EFFECTOR_TARGET),
        ACTION.lerobot: vec(ACTION),
    }
    ds = LeRobotDataset.create("ltdata/toy", fps=spec.fps, root=Path(root), features=features, use_videos=True)
    names = list(GOALS)
    for e in range(spec.episodes):
        task = names[e % len(names)]
        goal = np.asarray(GOALS[task]) * 0.8
        pos = rng.uniform(-0.6, 0.6, size=2)
        for _ in range(int(rng.integers(spec.min_steps, spec.max_steps + 1))):
            action = np.clip((goal - pos) * 0.25, -0.1, 0.1).astype(np.float32)
            ds.add_frame({
                lerobot_image_key(spec.camera): _render(pos, spec),
                EFFECTOR.lerobot: pos.astype(np.float32),
                EFFECTOR_TARGET.lerobot: (pos + action).astype(np.float32),
                ACTION.lerobot: action,
                LEROBOT_TASK: task,
            })
            pos = np.clip(pos + action + rng.normal(0, 0.01, size=2), -1, 1)
        ds.save_episode()
    ds.finalize()
    return Path(root)
