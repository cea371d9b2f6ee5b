"""ltdata's simulator next to the public Language-Table environment, on the same layouts.

The public env runs in its own venv, in a subprocess (`_sim_parity_public.py`, JSON lines over
stdin/stdout), so this process never imports it. Reported, with targets:
- render PSNR of the same layout (public reset -> the same block poses, arm joints and effector pose
  in ltdata): median >= 30 dB, min >= 25 dB over >= 50 layouts;
- arm tracking |effector - target| after each step of the same action sequence from the same layout:
  ltdata's mean within 1 mm of public's, max within 3 mm;
- closest-pair and spawn statistics over >= 300 resets per side: closest-pair medians within 5 mm;
- the share of ltdata's relative / block-to-block-relative / separate targets inside the public bounds
  (100 %), and the far share of block2relativelocation;
- instruction sets per family (BLOCK_4 and BLOCK_8): every sentence of ltdata's parity grammar is one
  the public sampler can produce and the other way round (100 % both ways);
- oracle success per family (BLOCK_8, 50 episodes, <= 201 steps) on both sides, Wilson 95 % intervals:
  ltdata >= 95 % and within 10 points of public's.

Make the public side once (docs/sim.md): a checkout (e.g. /work/ext/language-table) and a venv that
runs it; pass them with --public-repo / --public-python or LT_PUBLIC_REPO / LT_PUBLIC_PYTHON. Without
them the script says so and ends with `"met": null`.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table  # noqa: E402

from ltdata.schema import EFFECTOR, EFFECTOR_TARGET  # noqa: E402
from ltdata.sim import constants as C  # noqa: E402
from ltdata.sim.env import EnvConfig, LanguageTableEnv  # noqa: E402
from ltdata.sim.evaluate import EvalConfig, evaluate, wilson_interval  # noqa: E402
from ltdata.sim.instructions import phrasings, wordings  # noqa: E402
from ltdata.sim.render import ReferenceRenderer  # noqa: E402
from ltdata.sim.state import Layout  # noqa: E402
from ltdata.sim.tasks import inside_bounds  # noqa: E402

WORKER = Path(__file__).resolve().parent / "_sim_parity_public.py"
BOUNDED = ("block2relativelocation", "block2blockrelativelocation", "separate")
# The public blocks are meshes with y up, turned up by a quarter turn about x; ours have z up.
_UPRIGHT_INV = (-np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5))


class PublicEnv:
    """The public env in its own interpreter; each call is one JSON request and one JSON reply."""

    def __init__(self, python: str, repo: str):
        env = dict(os.environ, PYTHONPATH=repo, TF_CPP_MIN_LOG_LEVEL="3")
        self.proc = subprocess.Popen([python, str(WORKER)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.DEVNULL, text=True, env=env, cwd=repo)

    def __call__(self, cmd: str, **kw):
        self.proc.stdin.write(json.dumps({"cmd": cmd, **kw}) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the public env's process ended (exit {self.proc.poll()}) during {cmd!r}")
        reply = json.loads(line)
        if "error" in reply:
            raise RuntimeError(f"public env, {cmd}: {reply['error']}")
        return reply

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


def rgb(encoded: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(encoded), np.uint8).reshape(C.IMAGE_HEIGHT, C.IMAGE_WIDTH, 3)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 99.0 if mse == 0 else 10 * np.log10(255.0**2 / mse)


def to_layout(public: dict) -> Layout:
    """The public env's world as an ltdata Layout (block orientations turned to our z-up frame)."""
    import pybullet as p

    poses = []
    for pose in public["block_pose"]:
        _, orn = p.multiplyTransforms([0, 0, 0], pose[3:], [0, 0, 0], _UPRIGHT_INV)
        poses.append(list(pose[:3]) + list(orn))
    return Layout(tuple(public["blocks"]), np.array(poses), np.array(public["target"]), np.array(public["joints"]),
                  np.array(public["effector_pose"]))


def closest_pair(xy: np.ndarray) -> float:
    d = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
    return float(d[~np.eye(len(xy), dtype=bool)].min())


# --- measurements ------------------------------------------------------------------------------
def looks(pub: PublicEnv, n: int) -> dict:
    """PSNR of ltdata's render of the public layout against the public render (both renderers)."""
    pub("init", family="block2block", seed=11, render=True)
    env = LanguageTableEnv(EnvConfig(family=None, render_mode="fast"))
    ref = ReferenceRenderer(env._client, {}, (C.IMAGE_HEIGHT, C.IMAGE_WIDTH))
    fast, reference = [], []
    for _ in range(n):
        r = pub("reset", image=True)
        env.reset(options={"layout": to_layout(r["layout"])})
        fast.append(psnr(env.render_rgb(), rgb(r["rgb"])))
        reference.append(psnr(ref.render(), rgb(r["rgb"])))
    env.close()
    return {"psnr_fast": fast, "psnr_reference": reference}


def tracking(pub: PublicEnv, layouts: int, steps: int) -> dict:
    """|effector - target| after each step, the same random actions from the same layout."""
    pub("init", family="block2block", seed=12, render=False)
    env = LanguageTableEnv(EnvConfig(family=None, render_mode="none"))
    rng = np.random.default_rng(3)
    errs = {"public": [], "ltdata": []}
    for _ in range(layouts):
        r = pub("reset", image=False)
        env.reset(options={"layout": to_layout(r["layout"])})
        for a in rng.uniform(-0.05, 0.05, (steps, 2)):
            q = pub("step", action=a.tolist())
            errs["public"].append(float(np.hypot(*(np.array(q["effector"]) - q["target"]))))
            obs = env.step(a)[0]
            errs["ltdata"].append(float(np.hypot(*(obs[EFFECTOR.sim] - obs[EFFECTOR_TARGET.sim]))))
    env.close()
    return errs


def task_target(t, s) -> np.ndarray:
    """The point the public env bounds-checks: the relative target, B + offset, separate's goal."""
    if t.family == "block2relativelocation":
        return t.target_xy
    if t.family == "block2blockrelativelocation":
        return s.xy(t.condition.other) + np.asarray(C.SIDE_OFFSETS[t.condition.where])
    return t.goal_point(s)


def resets(pub: PublicEnv, n: int) -> dict:
    """Per side and family: closest pairs, block and effector spawns, task targets."""
    out: dict = {"public": {}, "ltdata": {}}
    per_family = max(1, n // len(BOUNDED))
    for fam in BOUNDED:
        pub("init", family=fam, seed=13, render=False)
        rows = [pub("reset", image=False) for _ in range(per_family)]
        out["public"][fam] = [{"xy": np.array(r["layout"]["block_pose"])[:, :2],
                               "target": np.array(r["layout"]["target"]),
                               "goal": r["task"].get("target"), "far": r["task"].get("magnitude", 0) > 0.2,
                               "solved": r["task"]["solved"]} for r in rows]
        env = LanguageTableEnv(EnvConfig(family=fam, render_mode="none"))
        mine = []
        for i in range(per_family):
            env.reset(seed=1000 * (BOUNDED.index(fam) + 1) + i)
            s, t = env.state(), env.task
            goal = task_target(t, s)
            mine.append({"xy": s.block_xy.copy(), "target": s.target_xy.copy(), "goal": goal,
                         "far": t.condition.distance == "far", "solved": t.success(s)})
        env.close()
        out["ltdata"][fam] = mine
    return out


def instruction_sets(pub: PublicEnv, boards: tuple[str, ...]) -> dict:
    """Per family and board: how much of each side's sentence set the other covers."""
    out = {}
    for board in boards:
        for fam in C.BENCHMARK_FAMILIES + C.EXTRA_FAMILIES:
            public = set()
            for sentences in pub("instructions", family=fam, block_mode=board)["conditions"].values():
                public.update(sentences)
            mine = {s for w in wordings(C.BLOCK_SETS[board], (fam,)) for s in phrasings("parity", w)}
            both = len(public & mine)
            out[f"{board} {fam}"] = {"public": len(public), "ltdata": len(mine), "ltdata_in_public": both / len(mine),
                                      "public_in_ltdata": both / len(public)}
    return out


def oracles(python: str, repo: str, episodes: int, public_episodes: int, workers: int) -> dict:
    """Oracle success per family: ltdata's evaluator, and the public eval loop with the public oracle
    (its episodes split into chunks over `workers` public processes, each chunk its own seed)."""
    out: dict = {"ltdata": {}, "public": {}}
    report = evaluate(EvalConfig(policy="oracle", episodes=episodes, workers=workers, seed=0))
    for f in report.families:
        out["ltdata"][f.family] = {"successes": f.successes, "episodes": f.episodes}
    chunk = 5
    if public_episodes < 1:
        return out
    jobs = [(fam, k, min(chunk, public_episodes - k * chunk)) for fam in C.BENCHMARK_FAMILIES
            for k in range((public_episodes + chunk - 1) // chunk)]
    queue = list(jobs)
    lock = threading.Lock()

    def run() -> None:
        pub = PublicEnv(python, repo)
        try:
            while True:
                with lock:
                    if not queue:
                        return
                    fam, k, n = queue.pop(0)
                pub("init", family=fam, seed=100 + k, render=False)
                eps = pub("oracle", episodes=n, max_steps=C.DEFAULT_MAX_STEPS - 1)["episodes"]
                with lock:
                    r = out["public"].setdefault(fam, {"successes": 0, "episodes": 0})
                    r["successes"] += sum(e["success"] for e in eps)
                    r["episodes"] += len(eps)
        finally:
            pub.close()

    threads = [threading.Thread(target=run) for _ in range(max(1, workers))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


# --- report ------------------------------------------------------------------------------------
def _reset_stats(fams: dict) -> dict:
    rows = [r for rs in fams.values() for r in rs]
    cp = np.array([closest_pair(r["xy"]) for r in rows])
    xy = np.concatenate([r["xy"] for r in rows])
    eff = np.array([r["target"] for r in rows])
    return {"resets": len(rows), "closest_median": float(np.median(cp)), "closest_p10": float(np.percentile(cp, 10)),
            "block_mean": xy.mean(0), "block_std": xy.std(0), "effector_std": eff.std(0),
            "inside": {f: float(np.mean([inside_bounds(np.asarray(r["goal"])) for r in rs])) for f, rs in fams.items()},
            "far_share": float(np.mean([r["far"] for r in fams["block2relativelocation"]])),
            "separate_solved": float(np.mean([bool(r["solved"]) for r in fams["separate"]]))}


def _xy(v) -> str:
    return " ".join(f"{x:.3f}" for x in v)


def _oracle_rates(orc: dict) -> dict:
    out: dict = {}
    for side, fams in orc.items():
        for fam, r in fams.items():
            lo, hi = wilson_interval(r["successes"], r["episodes"])
            rate = r["successes"] / r["episodes"]
            out.setdefault(side, {})[fam] = {"rate": rate, "ci": [lo, hi], "episodes": r["episodes"]}
    return out


def _oracle_ok(rates: dict) -> bool:
    """>= 95 % on every family, and within 10 points of the public oracle where it ran."""
    public = rates.get("public", {})
    ours = rates["ltdata"]
    return all(ours[f]["rate"] >= 0.95 and (f not in public or ours[f]["rate"] >= public[f]["rate"] - 0.10)
               for f in C.BENCHMARK_FAMILIES)


def summarise(looks_r: dict, track: dict, reset_r: dict, words: dict, orc: dict) -> dict:
    pf, pr = np.array(looks_r["psnr_fast"]), np.array(looks_r["psnr_reference"])
    print_table("render PSNR, ltdata vs public, same layout (dB)",
                [(name, f"{np.median(v):.1f}", f"{v.min():.1f}", len(v))
                 for name, v in (("fast", pf), ("reference", pr))],
                ("ltdata renderer", "median", "min", "layouts"))
    te = {k: np.array(v) * 1000 for k, v in track.items()}
    print_table("arm tracking |effector - target| after a step (mm)",
                [(k, f"{v.mean():.2f}", f"{np.median(v):.2f}", f"{v.max():.2f}", len(v)) for k, v in te.items()],
                ("side", "mean", "median", "max", "steps"))
    stats = {side: _reset_stats(fams) for side, fams in reset_r.items()}
    print_table("resets", [(side, st["resets"], f"{st['closest_median'] * 1000:.1f}", f"{st['closest_p10'] * 1000:.1f}",
                            _xy(st["block_mean"]), _xy(st["block_std"]), _xy(st["effector_std"]),
                            f"{st['far_share']:.0%}", f"{st['separate_solved']:.0%}",
                            " ".join(f"{st['inside'][f]:.0%}" for f in BOUNDED))
                           for side, st in stats.items()],
                ("side", "resets", "closest med mm", "p10 mm", "block xy mean", "block xy std", "effector std",
                 "far share", "separate solved", "targets inside (rel b2brel sep)"))
    print_table("instruction sets (parity grammar vs public sampler)",
                [(k, v["public"], v["ltdata"], f"{v['ltdata_in_public']:.1%}", f"{v['public_in_ltdata']:.1%}")
                 for k, v in words.items()],
                ("board family", "public", "ltdata", "ltdata in public", "public in ltdata"))
    rates = _oracle_rates(orc)

    def cell(side: str, fam: str) -> str:
        r = rates.get(side, {}).get(fam)
        return "-" if r is None else f"{r['rate']:.0%} [{r['ci'][0]:.0%}, {r['ci'][1]:.0%}] of {r['episodes']}"

    print_table("oracle success (BLOCK_8, Wilson 95 % interval)",
                [(f, cell("ltdata", f), cell("public", f)) for f in C.BENCHMARK_FAMILIES],
                ("family", "ltdata", "public"))
    lt, pb = stats["ltdata"], stats["public"]
    checks = {
        "psnr": bool(np.median(pf) >= 30 and pf.min() >= 25),
        "tracking": bool(abs(te["ltdata"].mean() - te["public"].mean()) <= 1
                         and abs(te["ltdata"].max() - te["public"].max()) <= 3),
        "bounds": all(v == 1.0 for v in lt["inside"].values()),
        "closest_pair": bool(abs(lt["closest_median"] - pb["closest_median"]) <= 0.005),
        "instructions": all(v["ltdata_in_public"] == 1.0 and v["public_in_ltdata"] == 1.0 for v in words.values()),
        "oracle": _oracle_ok(rates),
    }
    return {"bench": "sim_parity", "psnr_median_db": round(float(np.median(pf)), 1),
            "psnr_min_db": round(float(pf.min()), 1), "psnr_reference_median_db": round(float(np.median(pr)), 1),
            "tracking_mean_mm": {k: round(float(v.mean()), 2) for k, v in te.items()},
            "tracking_max_mm": {k: round(float(v.max()), 2) for k, v in te.items()},
            "closest_pair_median_mm": {k: round(v["closest_median"] * 1000, 1) for k, v in stats.items()},
            "resets": {k: v["resets"] for k, v in stats.items()},
            "inside_bounds": lt["inside"], "far_share": {k: round(v["far_share"], 3) for k, v in stats.items()},
            "instructions_equal": checks["instructions"],
            "oracle": {side: {f: round(v["rate"], 3) for f, v in fams.items()} for side, fams in rates.items()},
            "checks": checks,
            "target": {"psnr_median_db": 30, "psnr_min_db": 25, "tracking_mean_mm_diff": 1, "tracking_max_mm_diff": 3,
                       "inside_bounds": 1.0, "closest_pair_median_mm_diff": 5, "instructions": "equal",
                       "oracle": ">= 0.95 and within 0.10 of public"},
            "met": all(checks.values())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--public-repo", default=os.environ.get("LT_PUBLIC_REPO"),
                    help="checkout of google-research/language-table")
    ap.add_argument("--public-python", default=os.environ.get("LT_PUBLIC_PYTHON"), help="python of a venv that runs it")
    ap.add_argument("--quick", action="store_true", help="a smoke run: tiny counts, BLOCK_8 words, no public oracle")
    ap.add_argument("--layouts", type=int, help="layouts rendered on both sides (default 50; --quick 3)")
    ap.add_argument("--resets", type=int, help="resets per side (default 300; --quick 6)")
    ap.add_argument("--episodes", type=int, help="ltdata oracle episodes per family (default 50; --quick 1)")
    ap.add_argument("--public-episodes", type=int, help="public oracle episodes per family (default 50; --quick 0; "
                    "the public RRT oracle takes ~10-80 s an episode)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    repo, python = args.public_repo, args.public_python
    if not repo or not python or not (Path(repo) / "language_table" / "environments" / "language_table.py").is_file() \
            or not Path(python).is_file():
        print("no public Language-Table checkout and venv given (--public-repo/--public-python or LT_PUBLIC_REPO/"
              "LT_PUBLIC_PYTHON; docs/sim.md says how to make them): nothing to compare")
        print(json.dumps({"bench": "sim_parity", "public": None, "target": "see docs/sim.md", "met": None}))
        return
    defaults = (3, 6, 1, 0) if args.quick else (50, 300, 50, 50)
    for name, value in zip(("layouts", "resets", "episodes", "public_episodes"), defaults):
        if getattr(args, name) is None:
            setattr(args, name, value)
    pub = PublicEnv(python, repo)
    t0 = time.perf_counter()
    try:
        looks_r = looks(pub, args.layouts)
        track = tracking(pub, max(1, args.layouts // 5), 10 if args.quick else 30)
        reset_r = resets(pub, args.resets)
        words = instruction_sets(pub, ("BLOCK_8",) if args.quick else ("BLOCK_4", "BLOCK_8"))
    finally:
        pub.close()
    orc = oracles(python, repo, args.episodes, args.public_episodes, 1 if args.quick else args.workers)
    summary = summarise(looks_r, track, reset_r, words, orc)
    summary["quick"] = args.quick
    summary["counts"] = {"layouts": args.layouts, "resets_per_side": args.resets, "episodes": args.episodes,
                         "public_episodes": args.public_episodes}
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
