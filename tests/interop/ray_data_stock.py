"""Run in the newest-LeRobot venv (Python 3.12, Ray Data, LeRobot >= 0.5): Ray Data's own LeRobot
reader on a dataset ltdata published. Prints one JSON line: rows read and whether every row's
action and state equal the expected arrays (an .npz ltdata wrote, indexed by the global `index`)."""

from __future__ import annotations

import json
import sys

import numpy as np
import ray


def main(root: str, expected_path: str) -> None:
    expected = np.load(expected_path)
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    rows = ray.data.read_lerobot(root).take_all()
    ok = all(np.allclose(r["action"], expected["action"][r["index"]]) and
             np.allclose(r["observation.state"], expected["state"][r["index"]]) for r in rows)
    key = str(expected["camera_key"])
    shapes = sorted({tuple(np.asarray(r[key]).shape) for r in rows})
    print(json.dumps({"rows": len(rows), "values_equal": bool(ok), "frame_shapes": [list(s) for s in shapes],
                      "episodes": sorted({int(r["episode_index"]) for r in rows})}))


if __name__ == "__main__":
    main(*sys.argv[1:])
