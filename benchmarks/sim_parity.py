"""ltdata's simulator next to the public Language-Table environment, on the same layouts.

The public env runs in its own venv, in a subprocess (`sim_parity_public.py`, JSON lines over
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

WORKER = Path(__file__).resolve().parent / "sim_parity_public.py"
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
        out["public"][fam] = [{"xy": np.array(r["layout"]["block_pose"])[:, :2], "target": np.array(r["layout"]["target"]),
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


def instruction_sets(pub: PublicEnv) -> dict:
    """Per family and board: how much of each side's sentence set the other covers."""
    out = {}
    for board in ("BLOCK_4", "BLOCK_8"):
        for fam in C.BENCHMARK_FAMILIES + C.EXTRA_FAMILIES:
            public = set()
            for sentences in pub("instructions", family=fam, block_mode=board)["conditions"].values():
                public.update(sentences)
            mine = {s for w in wordings(C.BLOCK_SETS[board], (fam,)) for s in phrasings("parity", w)}
            both = len(public & mine)
            out[f"{board} {fam}"] = {"public": len(public), "ltdata": len(mine), "ltdata_in_public": both / len(mine),
                                      "public_in_ltdata": both / len(public)}
    return out


def oracles(pub: PublicEnv | None, episodes: int, workers: int) -> dict:
    out: dict = {"ltdata": {}, "public": {}}
    report = evaluate(EvalConfig(policy="oracle", episodes=episodes, workers=workers, seed=0))
    for f in report.families:
        out["ltdata"][f.family] = {"successes": f.successes, "episodes": f.episodes}
    if pub is not None:
        for fam in C.BENCHMARK_FAMILIES:
            pub("init", family=fam, seed=0, render=False)
            eps = pub("oracle", episodes=episodes, max_steps=C.DEFAULT_MAX_STEPS - 1)["episodes"]
            out["public"][fam] = {"successes": sum(e["success"] for e in eps), "episodes": len(eps)}
    return out


# --- report ------------------------------------------------------------------------------------
def summarise(looks_r: dict, track: dict, reset_r: dict, words: dict, orc: dict) -> dict:
    pf = np.array(looks_r["psnr_fast"])
    pr = np.array(looks_r["psnr_reference"])
    print_table("render PSNR, ltdata vs public, same layout (dB)", [
        ("fast", f"{np.median(pf):.1f}", f"{pf.min():.1f}", len(pf)),
        ("reference", f"{np.median(pr):.1f}", f"{pr.min():.1f}", len(pr))], ("ltdata renderer", "median", "min", "layouts"))
    te = {k: np.array(v) * 1000 for k, v in track.items()}
    print_table("arm tracking |effector - target| after a step (mm)", [
        (k, f"{v.mean():.2f}", f"{np.median(v):.2f}", f"{v.max():.2f}", len(v)) for k, v in te.items()],
        ("side", "mean", "median", "max", "steps"))
    stats = {}
    rows = []
    for side, fams in reset_r.items():
        all_rows = [r for rs in fams.values() for r in rs]
        cp = np.array([closest_pair(r["xy"]) for r in all_rows])
        xy = np.concatenate([r["xy"] for r in all_rows])
        eff = np.array([r["target"] for r in all_rows])
        inside = {f: float(np.mean([inside_bounds(np.asarray(r["goal"])) for r in rs])) for f, rs in fams.items()}
        far = float(np.mean([r["far"] for r in fams["block2relativelocation"]]))
        solved_sep = float(np.mean([bool(r["solved"]) for r in fams["separate"]]))
        stats[side] = {"resets": len(all_rows), "closest_median": float(np.median(cp)), "closest_p10": float(np.percentile(cp, 10)),
                       "block_mean": xy.mean(0).tolist(), "block_std": xy.std(0).tolist(), "effector_mean": eff.mean(0).tolist(),
                       "effector_std": eff.std(0).tolist(), "inside": inside, "far_share": far, "separate_solved": solved_sep}
        rows.append((side, len(all_rows), f"{np.median(cp) * 1000:.1f}", f"{np.percentile(cp, 10) * 1000:.1f}",
                     " ".join(f"{v:.3f}" for v in xy.mean(0)), " ".join(f"{v:.3f}" for v in xy.std(0)),
                     " ".join(f"{v:.3f}" for v in eff.std(0)), f"{far:.0%}", f"{solved_sep:.0%}",
                     " ".join(f"{inside[f]:.0%}" for f in BOUNDED)))
    print_table("resets", rows, ("side", "resets", "closest med mm", "p10 mm", "block xy mean", "block xy std",
                                 "effector std", "far share", "separate solved", "targets inside (rel b2brel sep)"))
    print_table("instruction sets (parity grammar vs public sampler)", [
        (k, v["public"], v["ltdata"], f"{v['ltdata_in_public']:.1%}", f"{v['public_in_ltdata']:.1%}") for k, v in words.items()],
        ("board family", "public", "ltdata", "ltdata in public", "public in ltdata"))
    orc_rows, orc_out = [], {}
    for fam in C.BENCHMARK_FAMILIES:
        row = [fam]
        for side in ("ltdata", "public"):
            r = orc[side].get(fam)
            if r is None:
                row.append("-")
                continue
            lo, hi = wilson_interval(r["successes"], r["episodes"])
            orc_out.setdefault(side, {})[fam] = {"rate": r["successes"] / r["episodes"], "ci": [lo, hi], "episodes": r["episodes"]}
            row.append(f"{r['successes'] / r['episodes']:.0%} [{lo:.0%}, {hi:.0%}] of {r['episodes']}")
        orc_rows.append(tuple(row))
    print_table("oracle success (BLOCK_8, Wilson 95 % interval)", orc_rows, ("family", "ltdata", "public"))
    lt, pb = stats["ltdata"], stats["public"]
    checks = {
        "psnr": bool(np.median(pf) >= 30 and pf.min() >= 25),
        "tracking": bool(abs(te["ltdata"].mean() - te["public"].mean()) <= 1 and abs(te["ltdata"].max() - te["public"].max()) <= 3),
        "bounds": all(v == 1.0 for v in lt["inside"].values()),
        "closest_pair": bool(abs(lt["closest_median"] - pb["closest_median"]) <= 0.005),
        "instructions": all(v["ltdata_in_public"] == 1.0 and v["public_in_ltdata"] == 1.0 for v in words.values()),
        "oracle": all(orc_out["ltdata"][f]["rate"] >= 0.95 and orc_out["ltdata"][f]["rate"] >= orc_out["public"][f]["rate"] - 0.10
                      for f in C.BENCHMARK_FAMILIES) if "public" in orc_out else False,
    }
    return {"bench": "sim_parity", "psnr_median_db": round(float(np.median(pf)), 1), "psnr_min_db": round(float(pf.min()), 1),
            "psnr_reference_median_db": round(float(np.median(pr)), 1),
            "tracking_mean_mm": {k: round(float(v.mean()), 2) for k, v in te.items()},
            "tracking_max_mm": {k: round(float(v.max()), 2) for k, v in te.items()},
            "closest_pair_median_mm": {k: round(v["closest_median"] * 1000, 1) for k, v in stats.items()},
            "resets": {k: v["resets"] for k, v in stats.items()},
            "inside_bounds": lt["inside"], "far_share": {k: round(v["far_share"], 3) for k, v in stats.items()},
            "instructions_equal": checks["instructions"],
            "oracle": {side: {f: round(v["rate"], 3) for f, v in fams.items()} for side, fams in orc_out.items()},
            "checks": checks,
            "target": {"psnr_median_db": 30, "psnr_min_db": 25, "tracking_mean_mm_diff": 1, "tracking_max_mm_diff": 3,
                       "inside_bounds": 1.0, "closest_pair_median_mm_diff": 5, "instructions": "equal",
                       "oracle": ">= 0.95 and within 0.10 of public"},
            "met": all(checks.values())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--public-repo", default=os.environ.get("LT_PUBLIC_REPO"), help="checkout of google-research/language-table")
    ap.add_argument("--public-python", default=os.environ.get("LT_PUBLIC_PYTHON"), help="python of a venv that runs it")
    ap.add_argument("--quick", action="store_true", help="small counts (< 1 minute of each side's work is not promised)")
    ap.add_argument("--layouts", type=int, default=50)
    ap.add_argument("--resets", type=int, default=300)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    repo, python = args.public_repo, args.public_python
    if not repo or not python or not (Path(repo) / "language_table" / "environments" / "language_table.py").is_file() \
            or not Path(python).is_file():
        print("no public Language-Table checkout and venv given (--public-repo/--public-python or LT_PUBLIC_REPO/"
              "LT_PUBLIC_PYTHON; docs/sim.md says how to make them): nothing to compare")
        print(json.dumps({"bench": "sim_parity", "public": None, "target": "see docs/sim.md", "met": None}))
        return
    if args.quick:
        args.layouts, args.resets, args.episodes = 5, 15, 4
    pub = PublicEnv(python, repo)
    t0 = time.perf_counter()
    try:
        looks_r = looks(pub, args.layouts)
        track = tracking(pub, max(2, args.layouts // 5), 30)
        reset_r = resets(pub, args.resets)
        words = instruction_sets(pub)
        orc = oracles(pub, args.episodes, args.workers)
    finally:
        pub.close()
    summary = summarise(looks_r, track, reset_r, words, orc)
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
