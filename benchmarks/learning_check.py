"""Generalisation check: does LAVA trained on oracle demonstrations from the pipeline solve
block2block on boards it has never seen? (a script, not a CI test)

collect --sim --policy oracle (block2block, BLOCK_4, seed 0: the evaluator's seeds 0..N-1) -> ingest
(--camera-latency auto) -> relabel-join -> publish LeRobot -> train LAVA within a wall-clock budget
(`time_budget_s`; in-simulator evaluation every --eval-every steps) -> `ltdata eval` on held-out
seeds (evaluation seed 1000: other boards and instructions) beside the random and oracle policies,
success with Wilson 95 % intervals. Target: LAVA >= random + 25 points and LAVA's interval above
random's. `--gpu` runs the same check at the paper's 180x320 and widths (bf16, channels_last and
torch.compile on CUDA), printing samples/s.

    python benchmarks/learning_check.py [--quick] [--minutes 60] [--episodes 300] [--workdir bench_out/learn]
    python benchmarks/learning_check.py --gpu [--minutes 6] [--episodes 400]
    python benchmarks/learning_check.py --checkpoint RUN/checkpoints/last   # evaluate an earlier run only
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cpu_minutes, print_table  # noqa: E402

FAMILY = "block2block"
BLOCK_SET = "BLOCK_4"
COLLECT_SEED, EVAL_SEED = 0, 1000  # evaluation boards the training data never saw
MARGIN = 0.25


def train_config(args: argparse.Namespace, cache: Path):
    """CPU: 96x54, conv 16/32/64/128, d_model 64, 2 fusion layers, augmentation on (the reasons are in
    docs/train.md); --gpu: the paper's LAVA at 180x320 with bf16, channels_last and compile."""
    from ltdata.policy.train import TrainConfig

    cfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, warmup_steps=args.warmup_steps,
                      val_every=max(args.steps // 10, 50),
                      checkpoint_every=args.steps, log_every=25, tensorboard=False,
                      time_budget_s=args.minutes * 60, device="cuda" if args.gpu else "cpu")
    if not args.gpu:
        m = cfg.model
        m.image_width, m.image_height = 96, 54
        m.conv_channels = [16, 32, 64, 128]
        m.d_model = m.ffn_dim = 64
        m.fusion_layers = 2
        m.head_width, m.head_bottleneck = 256, 64
        m.history = args.history
        cfg.loader.num_workers = 1
    else:
        cfg.loader.num_workers = 8
    cfg.loader.cache_dir = str(cache)
    cfg.loader.augment = args.augment
    cfg.sim_eval.every, cfg.sim_eval.families = args.eval_every, [FAMILY]
    cfg.sim_eval.episodes, cfg.sim_eval.workers, cfg.sim_eval.block_set = 10, args.workers, BLOCK_SET
    return cfg


def main() -> None:
    from ltdata.executor import LocalExecutor
    from ltdata.policy.train import train
    from ltdata.sim.collect import CollectConfig
    from ltdata.sim.demonstrations import oracle_dataset
    from ltdata.sim.oracle_collect import OracleCollectConfig

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="4 episodes, 1 training minute, 4 evaluation episodes")
    ap.add_argument("--gpu", action="store_true", help="the paper's 180x320 LAVA on CUDA")
    ap.add_argument("--minutes", type=float, default=60.0, help="training wall-clock budget")
    ap.add_argument("--steps", type=int, default=1_000_000, help="step cap (the budget usually ends training first)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3, help="Adam's rate (the paper's 1e-3)")
    ap.add_argument("--warmup-steps", type=int, default=0, help="linear warm-up of the rate over these steps")
    ap.add_argument("--history", type=int, default=4, help="frames per sample on the CPU (the paper's 4; the GPU "
                    "run keeps 4)")
    ap.add_argument("--no-augment", dest="augment", action="store_false", help="train without crop and colour jitter")
    ap.add_argument("--episodes", type=int, default=300, help="oracle demonstrations to collect")
    ap.add_argument("--eval-episodes", type=int, default=50, help="held-out evaluation episodes per policy")
    ap.add_argument("--eval-every", type=int, default=1000, help="in-simulator evaluation during training (0 = off)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--workdir", type=Path, default=Path("bench_out/learn"))
    ap.add_argument("--checkpoint", type=Path, help="evaluate this checkpoint of an earlier run (no collect/train)")
    args = ap.parse_args()
    if args.quick:
        args.episodes, args.minutes, args.eval_episodes, args.eval_every = 4, 1.0, 4, 0
    if args.gpu:
        args.batch_size = max(args.batch_size, 256)
    if args.checkpoint is not None:
        evaluate_and_report(args, args.checkpoint, args.checkpoint.parent.parent, {})
        return
    w, ex = args.workdir, LocalExecutor(args.workers)
    times = {}
    t0 = time.perf_counter()
    cfg = OracleCollectConfig((FAMILY,), args.episodes, recorder=CollectConfig(block_set=BLOCK_SET, seed=COLLECT_SEED))
    dataset = oracle_dataset(w, cfg, executor=ex)
    times["data_s"] = round(time.perf_counter() - t0, 1)
    t1, cpu1 = time.perf_counter(), cpu_minutes()
    run = train(dataset, w / "train", train_config(args, w / "cache"), on_row=lambda r: print(
        f"step {r['step']} loss {r['train_loss']:.4f} {r.get('samples_per_s', 0):.0f} samples/s", flush=True)
        if "train_loss" in r and r["step"] % 250 == 0 else None)
    times["train_s"] = round(time.perf_counter() - t1, 1)
    times["train_cpu_minutes"] = round(cpu_minutes() - cpu1, 1)  # the trainer, its loader and in-training evals
    evaluate_and_report(args, run.checkpoint, run.out, times)


def evaluate_and_report(args: argparse.Namespace, checkpoint: Path, run_dir: Path, times: dict[str, float]) -> None:
    from ltdata.sim.evaluate import EvalConfig, evaluate

    meta = json.loads((checkpoint / "policy.json").read_text())
    metrics = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]
    rows, fam = [], {}
    t = time.perf_counter()
    for name, policy in (("random", "random"), ("oracle", "oracle"), ("lava", str(checkpoint))):
        rep = evaluate(EvalConfig(policy=policy, families=(FAMILY,), episodes=args.eval_episodes, max_steps=100,
                                  seed=EVAL_SEED, block_set=BLOCK_SET, workers=args.workers,
                                  control_rate_hz=meta["control_rate_hz"], device="cuda" if args.gpu else "cpu"))
        fam[name] = rep.families[0]
        f = fam[name]
        rows.append((name, f"{f.success_rate:.0%}", f"[{f.success_ci[0]:.0%}, {f.success_ci[1]:.0%}]", f"{f.spl:.3f}"))
    times["eval_s"] = round(time.perf_counter() - t, 1)
    h, w = meta["image_size"]
    losses = [r for r in metrics if r.get("train_loss") is not None]
    print_table(f"generalisation: {FAMILY} on {args.eval_episodes} held-out {BLOCK_SET} boards "
                f"(eval seed {EVAL_SEED}); "
                f"LAVA {meta['step']} steps at {w}x{h}", rows, ("policy", "success", "Wilson 95 %", "SPL"))
    curve = [(r["step"], round(r["train_loss"], 4)) for r in losses[:: max(len(losses) // 12, 1)]]
    print(f"training loss by step: {curve}")
    for r in metrics:
        if "sim_success" in r:
            print(f"in-training eval at step {r['step']}: {r['sim_success']}")
    lava, rand = fam["lava"], fam["random"]
    met = lava.success_rate >= rand.success_rate + MARGIN and lava.success_ci[0] > rand.success_ci[1]
    print(json.dumps({"bench": "learning_check", "device": "cuda" if args.gpu else "cpu", "minutes": args.minutes,
                      "steps": meta["step"], "image_size": [w, h],
                      "samples_per_s": next((r["samples_per_s"] for r in reversed(losses)), None),
                      "train_loss": round(losses[-1]["train_loss"], 4) if losses else None, **times,
                      "success": {k: round(v.success_rate, 3) for k, v in fam.items()},
                      "wilson": {k: [round(c, 3) for c in v.success_ci] for k, v in fam.items()},
                      "target": f"lava >= random + {MARGIN:.0%} and lava's Wilson low > random's high",
                      "met": bool(met)}))


if __name__ == "__main__":
    main()
