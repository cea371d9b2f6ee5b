"""Learning check: does LAVA learn from simulated play? (a script, not a CI test)

collect --sim (BLOCK_4) -> ingest -> relabel-join -> publish LeRobot -> train (160x90, a conv pyramid
of half the paper's width so that a CPU gets through a useful number of steps; fixed step budget;
in-simulator evaluation every --eval-every steps) -> eval in the simulator on two families of the
collected play, next to the random and oracle policies. Prints a table of success per family and
ends with one JSON line (target: the trained policy beats random on every family).

    python benchmarks/learning_check.py [--quick] [--minutes 20] [--steps 1200] [--workdir bench_out/learn]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table  # noqa: E402

FAMILIES = ("block2block", "block2absolutelocation")  # both are behaviours of the scripted play


def main() -> None:
    from ltdata.config import load_pipeline
    from ltdata.executor import LocalExecutor
    from ltdata.policy.train import TrainConfig, train
    from ltdata.sim.collect import LABELS_DIR, RAW_DIR, CollectConfig, collect
    from ltdata.stages.ingest import ingest
    from ltdata.stages.publish import publish
    from ltdata.stages.relabel_join import relabel_join

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="1 simulated minute, 30 steps, 2 episodes per family")
    ap.add_argument("--minutes", type=float, default=20.0, help="simulated minutes of play to collect")
    ap.add_argument("--steps", type=int, default=1200, help="training steps (batch 32)")
    ap.add_argument("--eval-every", type=int, default=300, help="in-simulator evaluation during training (0 = off)")
    ap.add_argument("--channels", default="16,32,64,128", help="conv pyramid widths (the paper: 32,64,128,256)")
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes per family and policy")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--workdir", type=Path, default=Path("bench_out/learn"))
    ap.add_argument("--checkpoint", type=Path, help="evaluate this checkpoint of an earlier run (no collect/train); "
                    "its metrics.jsonl is read from the run directory two levels up")
    args = ap.parse_args()
    if args.quick:
        args.minutes, args.steps, args.episodes, args.eval_every = 1.0, 30, 2, 15
    if args.checkpoint is not None:
        evaluate_and_report(args, args.checkpoint, args.checkpoint.parent.parent)
        return
    ex = LocalExecutor(args.workers)
    w = args.workdir
    # at least two collect episodes: the split is by collect episode (stable hash), so one could be all validation
    collect(w / "sim", CollectConfig(minutes=args.minutes, episode_minutes=min(5.0, args.minutes / 2), block_set="BLOCK_4",
                                     seed=0), executor=ex)
    pipe = load_pipeline("language_table_sim")
    ingest(w / "sim" / RAW_DIR, w / "store", pipe, executor=ex, qa_plots=False)
    relabel_join(w / "store", sorted((w / "sim" / LABELS_DIR).glob("*.csv")), pipe.labels)
    publish(w / "store", w / "lerobot", pipe, executor=ex)
    cfg = TrainConfig(steps=args.steps, batch_size=32, val_every=max(args.steps // 5, 1), checkpoint_every=args.steps)
    cfg.model.image_height, cfg.model.image_width = 90, 160
    cfg.model.conv_channels = [int(c) for c in args.channels.split(",")]
    cfg.loader.num_workers = 1
    cfg.sim_eval.every, cfg.sim_eval.families = args.eval_every, list(FAMILIES)
    cfg.sim_eval.episodes, cfg.sim_eval.workers = max(args.episodes // 2, 1), args.workers
    run = train(w / "lerobot", w / "train", cfg, on_step=lambda i, n, loss: print(
        f"step {i}/{n} loss {loss:.4f}", flush=True) if i % 50 == 0 else None)

    evaluate_and_report(args, run.checkpoint, run.out)


def evaluate_and_report(args: argparse.Namespace, checkpoint: Path, run_dir: Path) -> None:
    from ltdata.sim.evaluate import EvalConfig, evaluate

    meta = json.loads((checkpoint / "policy.json").read_text())
    metrics = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]

    def at_checkpoint(key: str, digits: int) -> float | None:
        """The last logged `key` up to the checkpoint's step, rounded."""
        value = next((r[key] for r in reversed(metrics) if key in r and r["step"] <= meta["step"]), None)
        return None if value is None else round(value, digits)

    rows, success = [], {}
    for name, policy in (("random", "random"), ("oracle", "oracle"), ("lava", str(checkpoint))):
        rep = evaluate(EvalConfig(policy=policy, families=FAMILIES, episodes=args.episodes, max_steps=100,
                                  block_set="BLOCK_4", workers=args.workers, control_rate_hz=meta["control_rate_hz"]))
        for fam in rep.families:
            success[(name, fam.family)] = fam.success_rate
            rows.append((name, fam.family, f"{fam.success_rate:.0%}", f"{fam.spl:.3f}"))
    h, w = meta["image_size"]
    print_table(f"learning check: {args.minutes:g} sim min, {meta['step']} steps at {w}x{h}, {args.episodes} episodes/family",
                rows, ("policy", "family", "success", "SPL"))
    for r in metrics:
        if "sim_success" in r:
            print(f"in-training eval at step {r['step']}: " + ", ".join(f"{f} {v:.0%}" for f, v in r["sim_success"].items()))
    print(f"learning curve with in-simulator success: {run_dir / 'learning_curve.png'}")
    beats = all(success[("lava", f)] > success[("random", f)] for f in FAMILIES)
    print(json.dumps({"bench": "learning_check", "minutes": args.minutes, "steps": meta["step"],
                      "samples_per_s": at_checkpoint("samples_per_s", 1), "train_loss": at_checkpoint("train_loss", 4),
                      "val_loss": at_checkpoint("val_loss", 4),
                      "success": {f"{p}/{f}": round(v, 3) for (p, f), v in success.items()},
                      "target": "lava success > random on every family", "met": bool(beats)}))


if __name__ == "__main__":
    main()
