"""Simulator speed and fidelity, in one run.

Baseline: our env rendering like the public reference (TinyRenderer over the whole scene, 180x320,
every step, 24 substeps, IK every step). Fast: our default renderer with the same physics. Both
envs replay the same seeds and actions, so their frames show the same states (PSNR). Also: steps/s
without rendering, evaluator episodes/minute with 1 and 2 workers, and the oracle/random table of
the reference protocol (parity mode, BLOCK_8, seed 0, <= 201 steps; 50 episodes per family unless
--quick). The comparison with the public env itself is `benchmarks/sim_parity.py`.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ltdata.schema import SIM_RGB
from ltdata.sim import constants as C
from ltdata.sim.env import make_env
from ltdata.sim.evaluate import EvalConfig, evaluate


def run_env(mode: str, seeds: list[int], steps: int) -> tuple[float, list[np.ndarray]]:
    env = make_env(render_mode=mode, family="block2block")
    frames, elapsed = [], 0.0
    for seed in seeds:
        env.reset(seed=seed)
        actions = np.random.default_rng(seed).uniform(-0.03, 0.03, (steps, 2))
        for a in actions:
            t = time.perf_counter()
            obs = env.step(a)[0]
            elapsed += time.perf_counter() - t
            if SIM_RGB in obs:
                frames.append(obs[SIM_RGB])
    env.close()
    return len(seeds) * steps / elapsed, frames


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 99.0 if mse == 0 else 10 * np.log10(255.0**2 / mse)


def episodes_per_minute(workers: int, episodes: int) -> float:
    cfg = EvalConfig(policy="oracle", families=("block2block",), episodes=episodes, workers=workers, seed=1)
    t = time.perf_counter()
    evaluate(cfg)
    return episodes / (time.perf_counter() - t) * 60


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    seeds, steps = ([0], 20) if args.quick else ([0, 1, 2, 3], 75)
    base_sps, base_frames = run_env("reference", seeds, steps)
    fast_sps, fast_frames = run_env("fast", seeds, steps)
    bare_sps, _ = run_env("none", seeds, steps)
    scores = [psnr(a, b) for a, b in zip(base_frames, fast_frames)]
    n_eval = 4 if args.quick else 80  # enough episodes that the workers' start-up (a few s) does not dominate
    epm1 = episodes_per_minute(1, n_eval)
    epm2 = episodes_per_minute(2, n_eval)
    per_family = 1 if args.quick else C.DEFAULT_EPISODES
    tables = {pol: evaluate(EvalConfig(policy=pol, episodes=per_family, workers=2)) for pol in ("oracle", "random")}

    print(f"{'mode':<34}{'control steps/s':>16}")
    print(f"{'baseline (TinyRenderer, scene)':<34}{base_sps:>16.1f}")
    print(f"{'fast (cached bg + mirror)':<34}{fast_sps:>16.1f}")
    print(f"{'no rendering':<34}{bare_sps:>16.1f}")
    print(f"fast / baseline: {fast_sps / base_sps:.2f}x   PSNR fast vs baseline: median {np.median(scores):.1f} dB, "
          f"min {np.min(scores):.1f} dB over {len(scores)} frames")
    print(f"evaluator (oracle, block2block): {epm1:.1f} episodes/min with 1 worker, {epm2:.1f} with 2 "
          f"({epm2 / epm1:.2f}x)")
    print(f"\nreference protocol: BLOCK_8, seed 0, {per_family} episodes/family, <= {C.DEFAULT_MAX_STEPS} steps")
    print(f"{'family':<30}{'oracle success':>15}{'oracle SPL':>12}{'random success':>16}{'random SPL':>12}")
    for fo, fr in zip(tables["oracle"].families, tables["random"].families):
        print(f"{fo.family:<30}{fo.success_rate:>15.1%}{fo.spl:>12.3f}{fr.success_rate:>16.1%}{fr.spl:>12.3f}")
    oracle_wins = [e for e in tables["oracle"].episodes if e.success]
    bound_ok = np.mean([e.path_length >= e.shortest_path for e in oracle_wins]) if oracle_wins else 1.0
    print(f"p_i >= l_i on {bound_ok:.1%} of {len(oracle_wins)} oracle successes")

    ratio, workers = fast_sps / base_sps, epm2 / epm1
    met = bool(ratio >= 2.0 and np.median(scores) >= 35 and np.min(scores) >= 30 and workers >= 1.7)
    print(json.dumps({"bench": "sim", "fast_vs_baseline": round(ratio, 2), "target": 2.0,
                      "psnr_median_db": round(float(np.median(scores)), 1),
                      "psnr_min_db": round(float(np.min(scores)), 1), "workers_2_vs_1": round(workers, 2),
                      "workers_target": 1.7, "p_ge_l_share": round(float(bound_ok), 3),
                      "met": met}))


if __name__ == "__main__":
    main()
