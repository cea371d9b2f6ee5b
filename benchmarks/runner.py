"""Real-time runner in sim: tick jitter, instruction-to-action and camera-to-action latency at 5 Hz,
one robot vs two under one console (each simulated world in its own process, real time).

The policy is a trivial language-reading one, so the figures measure the runner, not a network.
Targets (issue 9): p99 tick error <= 20 ms and instruction-to-action <= one tick with two robots.
Instructions arrive at random moments at ~3.3 Hz (the paper's "new language at >= 3 Hz").
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table  # noqa: E402

from ltdata.robot.events import EventLog  # noqa: E402
from ltdata.robot.runner import RobotRunner  # noqa: E402
from ltdata.robot.session import Session  # noqa: E402
from ltdata.robot.sim_arm import SimArm, SimConfig, SimWorld  # noqa: E402

RATE_HZ = 5.0


class Words:
    control_rate_hz, image_size, observation_keys = RATE_HZ, (180, 320), ("rgb",)

    def reset(self, text):
        self.text = text

    def set_instruction(self, text):
        self.text = text

    def act(self, obs):
        return np.array([0.0, 0.005 if self.text.endswith("right") else -0.005], np.float32)


def measure(n_robots: int, seconds: float, seed: int = 0) -> dict[str, float]:
    events = EventLog()
    runners = []
    for i in range(n_robots):
        w = SimWorld(f"r{i}", SimConfig(family=None, seed=i, control_rate_hz=RATE_HZ))
        runners.append(RobotRunner(w.name, SimArm(w), w.camera, Words(), events, instruction="go left"))
    session = Session(runners, events)
    session.start()
    rng = np.random.default_rng(seed)
    t_end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < t_end:
        time.sleep(rng.uniform(0.2, 0.4))  # ~3.3 Hz, at random phases of the tick
        session.instruct("go right" if k % 2 == 0 else "go left")
        k += 1
    time.sleep(0.5)
    session.close()
    tick = np.concatenate([np.array(r.stats.tick_error_ns, float) for r in runners]) / 1e6
    i2a = np.concatenate([np.array(r.stats.instruction_to_action_ns, float) for r in runners]) / 1e6
    c2a = np.concatenate([np.array(r.stats.camera_to_action_ns, float) for r in runners]) / 1e6
    skipped = sum(r.arm.world.skipped_s for r in runners)
    return {
        "robots": n_robots, "ticks": int(sum(r.stats.ticks for r in runners)),
        "tick_p50_ms": float(np.percentile(tick, 50)), "tick_p99_ms": float(np.percentile(tick, 99)),
        "i2a_p50_ms": float(np.percentile(i2a, 50)), "i2a_p99_ms": float(np.percentile(i2a, 99)),
        "i2a_max_ms": float(i2a.max()), "c2a_p50_ms": float(np.percentile(c2a, 50)),
        "c2a_p99_ms": float(np.percentile(c2a, 99)), "instructions": k,
        "watchdog": int(sum(r.stats.watchdog_fires for r in runners)), "sim_behind_s": float(skipped),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="10 s per configuration")
    ap.add_argument("--seconds", type=float, default=60.0)
    args = ap.parse_args()
    seconds = 10.0 if args.quick else args.seconds
    rows = [measure(1, seconds), measure(2, seconds)]
    keys = ("robots", "ticks", "tick_p50_ms", "tick_p99_ms", "i2a_p50_ms", "i2a_p99_ms", "i2a_max_ms",
            "c2a_p50_ms", "c2a_p99_ms", "watchdog", "sim_behind_s")
    print_table(f"runner at {RATE_HZ:g} Hz, {seconds:g} s per row (tick = {1000 / RATE_HZ:.0f} ms; camera latency "
                "model 80 ms is inside camera-to-action)",
                [tuple(f"{r[k]:.1f}" if isinstance(r[k], float) else r[k] for k in keys) for r in rows], keys)
    two = rows[1]
    tick_ms = 1000 / RATE_HZ
    met = two["tick_p99_ms"] <= 20.0 and two["i2a_p99_ms"] <= tick_ms
    print(json.dumps({"bench": "runner", "tick_p99_ms_two_robots": round(two["tick_p99_ms"], 2),
                      "instruction_to_action_p99_ms_two_robots": round(two["i2a_p99_ms"], 1),
                      "camera_to_action_p50_ms_two_robots": round(two["c2a_p50_ms"], 1),
                      "tick_p99_ratio_two_vs_one": round(two["tick_p99_ms"] / max(rows[0]["tick_p99_ms"], 1e-3), 2),
                      "target": "tick p99 <= 20 ms and instruction-to-action p99 <= 200 ms (one tick), two robots",
                      "met": bool(met)}))


if __name__ == "__main__":
    main()
