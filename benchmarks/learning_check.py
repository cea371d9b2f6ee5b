"""Learning check: does LAVA learn from simulated play? (a script, not a CI test)

collect --sim (BLOCK_4) -> ingest -> relabel-join -> publish LeRobot -> train (160x90, fixed step
budget) -> eval in the simulator on two families, next to the random and oracle policies. Prints a
table of success per family and ends with one JSON line (target: the trained policy beats random
on every family).

    python benchmarks/learning_check.py [--quick] [--minutes 20] [--steps 3000] [--workdir bench_out/learn]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, summary_line  # noqa: E402

FAMILIES = ("block2block", "point2block")


def main() -> None:
    from ltdata.config import load_pipeline
    from ltdata.executor import LocalExecutor
    from ltdata.policy.train import TrainConfig, train
    from ltdata.sim.collect import LABELS_DIR, RAW_DIR, CollectConfig, collect
    from ltdata.sim.evaluate import EvalConfig, evaluate
    from ltdata.stages.ingest import ingest
    from ltdata.stages.publish import publish
    from ltdata.stages.relabel_join import relabel_join

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="1 simulated minute, 30 steps, 2 episodes per family")
    ap.add_argument("--minutes", type=float, default=20.0, help="simulated minutes of play to collect")
    ap.add_argument("--steps", type=int, default=3000, help="training steps")
    ap.add_argument("--episodes", type=int, default=20, help="evaluation episodes per family and policy")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--workdir", type=Path, default=Path("bench_out/learn"))
    args = ap.parse_args()
    if args.quick:
        args.minutes, args.steps, args.episodes = 1.0, 30, 2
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
    run = train(w / "lerobot", w / "train", cfg)

    rows, success = [], {}
    for name, policy in (("random", "random"), ("oracle", "oracle"), ("lava", str(run.checkpoint))):
        rep = evaluate(EvalConfig(policy=policy, families=FAMILIES, episodes=args.episodes, max_steps=100,
                                  block_set="BLOCK_4", workers=args.workers))
        for fam in rep.families:
            success[(name, fam.family)] = fam.success_rate
            rows.append((name, fam.family, f"{fam.success_rate:.0%}", f"{fam.spl:.2f}"))
    print_table(f"learning check: {args.minutes:g} sim min, {args.steps} steps at 160x90, {args.episodes} episodes/family",
                rows, ("policy", "family", "success", "SPL"))
    beats = all(success[("lava", f)] > success[("random", f)] for f in FAMILIES)
    summary_line("learning_check", minutes=args.minutes, steps=args.steps, train_loss=round(run.train_loss, 4),
                 val_loss=None if run.val_loss is None else round(run.val_loss, 4),
                 success={f"{p}/{f}": round(v, 3) for (p, f), v in success.items()},
                 target="lava success > random on every family", met=bool(beats))


if __name__ == "__main__":
    main()
