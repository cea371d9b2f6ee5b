"""Memorisation check: can LAVA, trained on a handful of oracle demonstrations from the pipeline,
redo them in the simulator? (a script, not a CI test)

collect --sim --policy oracle (block2block, BLOCK_4, the evaluator's seeds) -> ingest -> relabel-join
-> publish LeRobot -> train LAVA (reduced image size and widths, no augmentation, until the training
loss is small or the step budget is spent) -> `ltdata eval` of the checkpoint on the very seeds
(so the same boards and instructions) at the dataset's control rate, beside the oracle and random.
The trainer holds the last episode out as its validation split; it is evaluated too, apart.
Target: >= 75 % success from the training seeds within the 10-minute budget.

    python benchmarks/memorise.py [--quick] [--episodes 6] [--steps 1500] [--stop-loss 0.003] [--image-size 96x54]
                                  [--channels 8,16,32,64] [--d-model 64] [--lr-schedule constant|cosine]
                                  [--action-noise 0.003 --rollouts 4] [--workdir bench_out/memorise]

--action-noise/--rollouts: DART-style demonstrations (`ltdata collect --sim --policy oracle --action-noise
--rollouts`): each seed recorded `--rollouts` times, the arm executing the oracle's commands plus noise
and the dataset holding the oracle's corrections; the evaluation seeds and instructions are the same.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cpu_minutes, print_table  # noqa: E402

TARGET = 0.75
SEED = 0


def build_dataset(workdir: Path, episodes: int, workers: int, action_noise: float = 0.0, rollouts: int = 1) -> Path:
    """Oracle block2block demonstrations through the whole chain, every episode in the train split."""
    from ltdata.executor import LocalExecutor
    from ltdata.sim.collect import CollectConfig
    from ltdata.sim.demonstrations import oracle_dataset
    from ltdata.sim.oracle_collect import OracleCollectConfig

    cfg = OracleCollectConfig(("block2block",), episodes, recorder=CollectConfig(block_set="BLOCK_4", seed=SEED),
                              action_noise=action_noise, rollouts=rollouts)
    return oracle_dataset(workdir, cfg, executor=LocalExecutor(workers), overrides={"publish.validation_share": 0.0})


def train_config(args: argparse.Namespace, cache: Path):
    """A small LAVA (the paper's structure, narrower) and a loader fit for a few hundred samples."""
    from ltdata.policy.train import TrainConfig

    cfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, lr_schedule=args.lr_schedule,
                      warmup_steps=args.warmup_steps, val_every=max(args.steps // 4, 1),
                      checkpoint_every=args.steps, log_every=25, tensorboard=False, stop_loss=args.stop_loss,
                      time_budget_s=args.train_minutes * 60)
    m = cfg.model
    m.image_width, m.image_height = (int(v) for v in args.image_size.lower().split("x"))
    m.conv_channels = [int(c) for c in args.channels.split(",")]
    m.token_levels = [int(v) for v in args.token_levels.split(",")]
    m.d_model = m.ffn_dim = args.d_model
    m.fusion_layers = 2
    m.head_width, m.head_bottleneck = 4 * args.d_model, args.d_model
    m.dropout = 0.0  # memorising: nothing to regularise
    cfg.loader.augment = args.augment  # off by default: the same boards are evaluated
    cfg.loader.num_workers = 0  # epochs of a few batches: a worker process per epoch would cost more than the work
    cfg.loader.shuffle_buffer = 256
    cfg.loader.cache_dir = str(cache)  # decode each episode once
    return cfg


def eval_indices(dataset: Path) -> tuple[list[int], list[int]]:
    """Evaluator episode indices of the trainer's train and validation episodes (from the sidecar's scene);
    a seed with a rollout in the train split is a training seed, held out only when none is."""
    from ltdata.formats import lerobot as lr
    from ltdata.policy.loader import LeRobotDatasetInfo

    side = lr.read_sidecar(dataset).to_pylist()
    index = [json.loads(r["source_sim"])["index"] for r in side]
    train, val = LeRobotDatasetInfo(dataset, "").split(0.05)
    seen = {index[e.index] for e in train}
    return sorted(seen), sorted({index[e.index] for e in val} - seen)


def main() -> None:
    from ltdata.policy.train import train
    from ltdata.sim.evaluate import EvalConfig, evaluate

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="3 episodes, 40 steps at 64x36: proves the chain runs")
    ap.add_argument("--episodes", type=int, default=6, help="oracle episodes (the last is the validation split)")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--image-size", default="96x54", help="WIDTHxHEIGHT")
    ap.add_argument("--channels", default="8,16,32,64", help="conv pyramid widths (the paper: 32,64,128,256)")
    ap.add_argument("--d-model", type=int, default=64, help="token width (the paper: 128)")
    ap.add_argument("--token-levels", default="2,3,4", help="pyramid levels made visual tokens (the paper: 2,3,4)")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--lr-schedule", choices=("constant", "cosine"), default="constant",
                    help="cosine: the rate falls to 0 at --steps (measured: slower to a small loss here)")
    ap.add_argument("--warmup-steps", type=int, default=0)
    ap.add_argument("--augment", action="store_true", help="the loader's random crop and colour jitter")
    ap.add_argument("--stop-loss", type=float, default=0.003, help="stop once the logged training loss is below this")
    ap.add_argument("--train-minutes", type=float, default=0.0, help="training wall-clock budget (0: none)")
    ap.add_argument("--max-steps", type=int, default=100, help="evaluation step limit per episode")
    ap.add_argument("--action-noise", type=float, default=0.0, help="std (m) of the executed commands' noise (0: off)")
    ap.add_argument("--rollouts", type=int, default=1, help="recordings of each seed (needs --action-noise)")
    ap.add_argument("--delays", default="0,1,3,6,12,24",
                    help="robustness: evaluate LAVA again with its first action delayed by these substeps ('' = skip)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--workdir", type=Path, default=Path("bench_out/memorise"))
    ap.add_argument("--checkpoint", type=Path, help="evaluate this checkpoint of an earlier run in --workdir only")
    args = ap.parse_args()
    if args.quick:
        args.episodes, args.steps, args.image_size, args.max_steps = 3, 40, "64x36", 40
    w = args.workdir
    t0 = time.perf_counter()
    t_data = t_train = 0.0
    if args.checkpoint is None:
        shutil.rmtree(w / "train", ignore_errors=True)  # the data stages resume when up to date
        if (w / "args.json").exists() and json.loads((w / "args.json").read_text()) != [args.action_noise,
                                                                                          args.rollouts]:
            shutil.rmtree(w, ignore_errors=True)  # other demonstrations: no stale episodes in the dataset
        w.mkdir(parents=True, exist_ok=True)
        (w / "args.json").write_text(json.dumps([args.action_noise, args.rollouts]))
        dataset = build_dataset(w, args.episodes, args.workers, args.action_noise, args.rollouts)
        t_data = time.perf_counter() - t0
        t1 = time.perf_counter()
        run = train(dataset, w / "train", train_config(args, w / "cache"), on_row=lambda r: print(
            f"step {r['step']}/{args.steps} loss {r['train_loss']:.4f} {r.get('samples_per_s', 0):.0f} samples/s",
            flush=True) if "train_loss" in r else None)
        t_train = time.perf_counter() - t1
        checkpoint = run.checkpoint
    else:  # evaluate an earlier run of this workdir
        dataset, checkpoint = w / "lerobot", args.checkpoint
    meta = json.loads((checkpoint / "policy.json").read_text())
    train_idx, val_idx = eval_indices(dataset)
    assert set(train_idx) <= set(range(args.episodes)), train_idx  # the evaluator's seeds 0..episodes-1
    rows, success = [], {}
    t2 = time.perf_counter()

    def wins_of(policy: str, delay: int = 0) -> list[bool]:
        rep = evaluate(EvalConfig(policy=policy, families=("block2block",), episodes=args.episodes,
                                  max_steps=args.max_steps, seed=SEED, block_set="BLOCK_4", workers=args.workers,
                                  control_rate_hz=meta["control_rate_hz"], start_delay_substeps=delay))
        return [e.success for e in rep.episodes]

    wins_by: dict[str, list[bool]] = {}
    for name, policy in (("random", "random"), ("oracle", "oracle"), ("lava", str(checkpoint))):
        wins = wins_by[name] = wins_of(policy)
        success[name] = (sum(wins[i] for i in train_idx) / len(train_idx), [wins[i] for i in val_idx])
        rows.append((name, f"{success[name][0]:.0%} ({sum(wins[i] for i in train_idx)}/{len(train_idx)})",
                     " ".join("yes" if v else "no" for v in success[name][1]) or "-"))
    t_eval = time.perf_counter() - t2
    total, cpu_min = time.perf_counter() - t0, cpu_minutes()  # the check's budget: data, training, evaluation
    delays = [int(d) for d in args.delays.split(",") if d.strip()]
    by_delay = {d: [(wins_of(str(checkpoint), d) if d else wins_by["lava"])[i] for i in train_idx] for d in delays}
    metrics = [json.loads(x) for x in (w / "train" / "metrics.jsonl").read_text().splitlines() if x.strip()]
    losses = [r["train_loss"] for r in metrics if r.get("train_loss") is not None]
    print_table(f"memorisation: {len(train_idx)} training seeds (+{len(val_idx)} held out), {meta['step']} steps at "
                f"{args.image_size}, channels {args.channels}, d_model {args.d_model}, "
                f"final train loss {losses[-1]:.4f}",
                rows,
                ("policy", "success on the training seeds", "held-out seed"))
    if by_delay:
        print_table("robustness: LAVA on the training seeds, the first action delayed by N physics substeps "
                    "(the world moves by micrometres)",
                    [(d, " ".join("Y" if w else "." for w in v), f"{sum(v) / len(v):.0%}")
                     for d, v in by_delay.items()],
                    ("delay (substeps)", "seeds " + " ".join(str(i) for i in train_idx), "success"))
    perturbed = [w for v in by_delay.values() for w in v]
    print(f"time: data {t_data:.0f} s, training {t_train:.0f} s, evaluation {t_eval:.0f} s, total {total:.0f} s "
          f"wall, {cpu_min:.1f} CPU minutes (the robustness evaluations after it: "
          f"{cpu_minutes() - cpu_min:.1f} CPU minutes more)")
    print(json.dumps({"bench": "memorise", "episodes": args.episodes, "action_noise": args.action_noise,
                      "rollouts": args.rollouts, "training_seeds": len(train_idx), "steps": meta["step"],
                      "image_size": args.image_size,
                      "d_model": args.d_model, "token_levels": args.token_levels, "lr_schedule": args.lr_schedule,
                      "augment": args.augment,
                      "channels": args.channels, "first_train_loss": round(losses[0], 4),
                      "final_train_loss": round(losses[-1], 4), "lava_train_success": round(success["lava"][0], 3),
                      "oracle_train_success": round(success["oracle"][0], 3),
                      "random_train_success": round(success["random"][0], 3),
                      "lava_heldout_success": success["lava"][1],
                      "lava_train_success_by_delay": {d: round(sum(v) / len(v), 3) for d, v in by_delay.items()},
                      "lava_train_success_perturbed": round(sum(perturbed) / len(perturbed), 3) if perturbed else None,
                      "minutes": round(total / 60, 2),
                      "cpu_minutes": round(cpu_min, 2),
                      "target": f"lava success on the training seeds >= {TARGET:.0%} within 10 CPU minutes",
                      "met": bool(success["lava"][0] >= TARGET and cpu_min <= 10)}))


if __name__ == "__main__":
    main()
