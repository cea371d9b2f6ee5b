"""Action replay of oracle demonstrations through the whole chain, and what the check catches.

collect --sim --policy oracle (every benchmark family) -> ingest (the true latency given, and
--camera-latency auto) -> relabel-join -> publish LeRobot -> `ltdata.sim.replay.replay_dataset`.
Per ingest: success agreement and the median over episodes of the max block position error.
Beside them, the same true-latency dataset with a defect injected into what the replay applies
(actions one tick late, actions from the measured effector instead of the commanded target, the
actions played at half the rate): the check must tell them apart from good data.

    python benchmarks/replay.py [--quick] [--episodes 5] [--latency 0.08] [--workdir bench_out/replay]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table  # noqa: E402

FAMILIES = ("block2block", "block2absolutelocation", "block2relativelocation", "block2blockrelativelocation",
            "separate")
TARGET_AGREEMENT, TARGET_MEDIAN_MM = 0.95, 5.0


def _defects(jobs: list) -> dict[str, list]:
    """Each job with one upstream defect applied to what gets replayed."""
    def late(j):
        return replace(j, actions=np.concatenate([np.zeros((1, 2)), j.actions[:-1]]))

    def measured(j):
        d = np.diff(j.effector, axis=0)
        return replace(j, actions=np.concatenate([d, d[-1:]]))

    def half_rate(j):
        return replace(j, fps=5)

    return {"actions one tick late": [late(j) for j in jobs],
            "actions from the measured effector": [measured(j) for j in jobs],
            "actions at half the rate (5 Hz)": [half_rate(j) for j in jobs]}


def _row(name: str, eps: list) -> tuple[tuple, dict]:
    from ltdata.sim.replay import ReplayReport

    s = ReplayReport(Path(name), 0, eps).summary()
    row = (name, s["replayed"], f"{100 * s['success_agreement']:.1f} %", f"{s['median_max_block_error_mm']:.4f}",
           f"{s['max_block_error_mm']:.3f}", f"{s['median_max_effector_error_mm']:.4f}")
    return row, s


def _collected(sim: Path) -> dict[str, int]:
    """Episodes and oracle successes of a collection, from its manifests."""
    results = [json.loads(p.read_text())["extra"]["result"] for p in sorted(sim.glob("raw/*/manifest.json"))]
    return {"episodes": len(results), "successes": sum(r["success"] for r in results)}


def _methods(store_root: Path) -> dict[str, int]:
    """How ingest chose each episode's camera latency (configured, estimated, aggregate, fallback)."""
    from ltdata.store import Store

    store, out = Store.open(store_root), {}
    for eid in store.episodes().column("episode_id").to_pylist():
        for cam in store.episode_meta(eid)["cameras"].values():
            out[cam["latency"]["method"]] = out.get(cam["latency"]["method"], 0) + 1
    return out


def main() -> None:
    from ltdata.executor import LocalExecutor
    from ltdata.sim.collect import CollectConfig
    from ltdata.sim.demonstrations import oracle_dataset
    from ltdata.sim.oracle_collect import OracleCollectConfig
    from ltdata.sim.replay import load_jobs, replay_episode, replay_png

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="1 episode per family")
    ap.add_argument("--episodes", type=int, default=5, help="oracle episodes per family")
    ap.add_argument("--block-set", default="BLOCK_8")
    ap.add_argument("--latency", type=float, default=0.08, help="the simulated camera's latency (s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--workdir", type=Path, default=Path("bench_out/replay"))
    args = ap.parse_args()
    if args.quick:
        args.episodes = 1
    w, ex = args.workdir, LocalExecutor(args.workers)
    shutil.rmtree(w, ignore_errors=True)
    t0 = time.perf_counter()
    cfg = OracleCollectConfig(FAMILIES, args.episodes, recorder=CollectConfig(block_set=args.block_set,
                                                                              latency_s=args.latency, seed=args.seed))
    rows, figures, datasets = [], {}, {}
    for mode, key, latency in (("true latency", "true", args.latency), ("--camera-latency auto", "auto", "auto")):
        if key == "auto":  # the same raw episodes, ingested again
            (w / key).mkdir(parents=True)
            (w / key / "sim").symlink_to((w / "true" / "sim").resolve())
        ds = oracle_dataset(w / key, cfg, latency=latency, executor=ex)
        _, jobs = load_jobs(ds, None)
        datasets[key] = jobs
        eps = list(ex.map_ordered(replay_episode, jobs))
        methods = ", ".join(f"{k} {v}" for k, v in sorted(_methods(w / key / "store").items()))
        row, s = _row(f"{mode} ({methods})", eps)
        rows.append(row)
        figures[key] = s
        worst = max((e for e in eps if e.skipped is None), key=lambda e: e.max_block_error_m or 0.0, default=None)
        if worst is not None:
            figures[key]["png"] = str(replay_png(worst, w / f"replay_worst_{key}.png"))
    col = _collected(w / "true" / "sim")
    print(f"collected {col['episodes']} oracle episodes ({col['successes']} successes); "
          f"{time.perf_counter() - t0:.0f} s so far",
          flush=True)
    defects = {}
    for name, jobs in _defects(datasets["true"]).items():
        row, s = _row(name, list(ex.map_ordered(replay_episode, jobs)))
        rows.append(row)
        defects[name] = {"agreement": s["success_agreement"],
                         "median_max_block_error_mm": s["median_max_block_error_mm"]}
    print_table(f"action replay: {col['episodes']} oracle episodes ({args.block_set}, {len(FAMILIES)} families, camera "
                f"latency {1e3 * args.latency:.0f} ms) through collect -> ingest -> relabel-join -> publish", rows,
                ("replayed data", "episodes", "success agrees", "median max block err mm", "max block err mm",
                 "median max effector err mm"))
    print(f"worst episodes: {figures['true'].get('png')}, {figures['auto'].get('png')}; "
          f"{time.perf_counter() - t0:.0f} s")
    met = all(f["replayed"] >= min(20, col["episodes"]) and f["success_agreement"] >= TARGET_AGREEMENT
              and f["median_max_block_error_mm"] <= TARGET_MEDIAN_MM for f in figures.values())
    print(json.dumps({"bench": "replay", "episodes": col["episodes"], "oracle_successes": col["successes"],
                      **{f"{k}_{m}": figures[k][m] for k in ("true", "auto")
                         for m in ("replayed", "success_agreement", "median_max_block_error_mm", "max_block_error_mm")},
                      "defects": defects,
                      "target": f"agreement >= {TARGET_AGREEMENT:.0%} and median max block error <= "
                                f"{TARGET_MEDIAN_MM} mm "
                                "on >= 20 episodes, true and auto latency", "met": bool(met)}))


if __name__ == "__main__":
    main()
