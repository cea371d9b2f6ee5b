"""`ltdata collect --sim` throughput: simulated minutes per wall minute with 1 and 2 workers, at
320x180 and 640x360, and the share of time spent rendering camera frames (30 Hz).

Every configuration collects the same episodes (same seed), so the rows differ only in workers and
camera size. The figure of merit is the 2-worker speed-up at 320x180 (a ratio; target 1.6x on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import print_table  # noqa: E402

from ltdata.executor import LocalExecutor  # noqa: E402
from ltdata.sim.collect import CollectConfig, collect  # noqa: E402

TARGET_SPEEDUP = 1.6


def run(workers: int, size: tuple[int, int], episodes: int, seconds: float) -> tuple[float, float]:
    """(simulated minutes per wall minute, render share) of one collection."""
    cfg = CollectConfig(minutes=episodes * seconds / 60, episode_minutes=seconds / 60, width=size[0], height=size[1],
                        seed=1)
    root = Path(tempfile.mkdtemp(prefix="ltdata-bench-collect-"))
    try:
        t = time.perf_counter()
        report = collect(root, cfg, executor=LocalExecutor(workers))
        wall = time.perf_counter() - t
    finally:
        shutil.rmtree(root, ignore_errors=True)
    s = report.summary()
    return s["sim_minutes"] / (wall / 60), s["render_share"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="2 episodes of 4 s per configuration")
    args = ap.parse_args()
    episodes, seconds = (2, 4.0) if args.quick else (4, 30.0)
    rows, speed = [], {}
    for size in ((320, 180), (640, 360)):
        for workers in (1, 2):
            rate, share = run(workers, size, episodes, seconds)
            speed[(size, workers)] = rate
            rows.append((f"{size[0]}x{size[1]}", workers, f"{rate:.2f}", f"{100 * share:.0f} %"))
    print_table(f"simulated play, {episodes} episodes x {seconds:g} s per row", rows,
                ("camera", "workers", "sim min / wall min", "rendering"))
    small, large = speed[((320, 180), 2)] / speed[((320, 180), 1)], speed[((640, 360), 2)] / speed[((640, 360), 1)]
    size_cost = speed[((320, 180), 1)] / speed[((640, 360), 1)]
    print(f"\n2-worker speed-up: {small:.2f}x at 320x180, {large:.2f}x at 640x360; 640x360 costs {size_cost:.2f}x")
    print(json.dumps({"bench": "collect", "speedup_2_workers": round(small, 3),
                      "speedup_2_workers_640": round(large, 3), "cost_640_vs_320": round(size_cost, 3),
                      "sim_min_per_wall_min_1w": round(speed[((320, 180), 1)], 3),
                      "target": TARGET_SPEEDUP, "met": bool(small >= TARGET_SPEEDUP)}))


if __name__ == "__main__":
    main()
