"""Run by ANOTHER interpreter: a separate venv with a stock, newest LeRobot (Python 3.12).

    python lerobot_stock.py read DATASET EXPECTED.npz   # stock LeRobotDataset reads an ltdata dataset
    python lerobot_stock.py write OUT                    # stock LeRobot writes a dataset for ltdata to read

It imports nothing from ltdata (that venv does not have it) and prints one JSON line.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def read(root: str, expected_path: str) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    want = np.load(expected_path)
    ds = LeRobotDataset("local/ltdata", root=root, video_backend="torchcodec")
    actions = np.stack([ds[i]["action"].numpy() for i in range(len(ds))])
    states = np.stack([ds[i]["observation.state"].numpy() for i in range(len(ds))])
    frame = ds[len(ds) // 2][want["camera_key"].item()].numpy()
    np.testing.assert_array_equal(actions, want["action"])
    np.testing.assert_array_equal(states, want["state"])
    return {"frames": len(ds), "episodes": ds.num_episodes, "fps": ds.fps, "frame_shape": list(frame.shape),
            "frame_mean": float(frame.mean()), "tasks": sorted(ds.meta.tasks.index.tolist())}


def write(out: str) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {"observation.images.cam": {"dtype": "video", "shape": (48, 64, 3),
                                        "names": ["height", "width", "channels"]},
             "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
             "action": {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]}}
    ds = LeRobotDataset.create("local/stock", fps=10, root=out, features=feats, use_videos=True)
    for e in range(2):
        for k in range(6):
            img = np.zeros((48, 64, 3), np.uint8)
            img[:, : 8 * (k + 1)] = 200  # a bar that grows: frame k is recognisable after lossy coding
            ds.add_frame({"observation.images.cam": img, "observation.state": np.array([k, e], np.float32),
                          "action": np.array([0.01 * k, -0.01 * e], np.float32), "task": f"stock task {e}"})
        ds.save_episode()
    ds.finalize()
    import lerobot

    return {"lerobot": lerobot.__version__, "root": out}


if __name__ == "__main__":
    mode, *args = sys.argv[1:]
    print(json.dumps(read(*args) if mode == "read" else write(*args)))
