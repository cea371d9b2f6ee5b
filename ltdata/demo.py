"""The end-to-end demo on built-in simulated data (the README's main job).

collect --sim -> ingest (latency auto) -> relabel-join -> stats -> publish LeRobot + RLDS -> validate
-> a short LAVA training run -> evaluation of the oracle and of that checkpoint in the simulator.
Everything runs at the simulator's 10 Hz control rate, so the trained policy can be evaluated.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .config import apply_overrides, load_pipeline
from .executor import LocalExecutor
from .stages.ingest import ingest
from .store import Store


@dataclass
class DemoResult:
    out: Path
    steps: dict[str, Any] = field(default_factory=dict)


def run_demo(out: str | Path, *, minutes: float = 1.0, episode_minutes: float = 0.5, train_steps: int = 15,
             workers: int = 2, say: Callable[[str], None] = print) -> DemoResult:
    from .sim.collect import LABELS_DIR, RAW_DIR, CollectConfig, CollectTruth, collect

    out = Path(out)
    result = DemoResult(out)
    executor = LocalExecutor(workers)
    latency = 0.095
    start = time.perf_counter()
    print_ = say

    def say(line: str) -> None:  # noqa: F811 - the same sink, with the elapsed time on stage lines
        print_(f"{line}  ({time.perf_counter() - start:.0f} s)" if line.startswith("[") else line)

    say(f"[1] ltdata collect --sim: {minutes:g} simulated minute(s) of play, true camera latency {latency * 1e3:.0f} ms")
    collected = collect(out / "sim", CollectConfig(minutes=minutes, episode_minutes=episode_minutes, latency_s=latency,
                                                   seed=0), executor=executor)
    result.steps["collect"] = collected.summary()
    raw = out / "sim" / RAW_DIR
    pipe = apply_overrides(load_pipeline("language_table_sim"), {"camera.latency": "auto"})

    say("[2] ltdata ingest --pipeline language_table_sim --camera-latency auto")
    report = ingest(raw, out / "store", pipe, executor=executor)
    result.steps["ingest"] = report.summary()
    store = Store.open(out / "store")
    for ep in store.episodes().to_pylist():
        truth = CollectTruth.load(raw / ep["episode_id"])
        say(f"    {ep['episode_id']}: {ep['n_steps']} steps in {ep['n_runs']} run(s), latency "
            f"{ep['latency_s'] * 1e3:.1f} ms ({ep['latency_method']}; true {truth.latency_s * 1e3:.1f} ms)")
    say(f"    QA pictures: {store.root}/episodes/*/sync_qa.png")

    from .stages.relabel_join import relabel_join
    from .stats import compute_stats, stats_png

    say("[3] ltdata relabel-join (the collector's hindsight labels, some noisy)")
    rj = relabel_join(store.root, sorted((out / "sim" / LABELS_DIR).glob("*.csv")), pipe.labels)
    result.steps["relabel_join"] = rj.summary()
    say(f"    {rj.segments} segment(s) from {rj.labels_read} label(s); merged duplicates {rj.merged_duplicates}, "
        f"split at gaps {rj.split_labels}, rejects {len(rj.rejects)} (reasons in {store.root}/rejects.jsonl)")
    st = compute_stats(store)
    result.steps["stats"] = st.to_dict()
    say(f"[4] ltdata stats: {st.demonstrations} demos, {st.unique_instructions} unique instructions, "
        f"instruction/collect hours {100 * st.demo_over_collect:.1f} % (union {100 * st.union_over_collect:.1f} %) "
        f"-> {stats_png(store, store.root / 'stats.png')}")

    from .formats.lerobot import validate
    from .stages.publish import publish

    say("[5] ltdata publish --format lerobot, then ltdata validate")
    rep = publish(store.root, out / "lerobot", pipe, executor=executor)
    result.steps["publish_lerobot"] = rep.summary()
    violations = validate(out / "lerobot")
    say(f"    {rep.episodes} LeRobot episodes, {rep.frames} frames, {rep.tasks} tasks -> {out / 'lerobot'} "
        f"(validate: {len(violations)} violation(s); open with ltdata.load or LeRobotDataset)")
    say("[6] ltdata publish --format rlds")
    rep = publish(store.root, out / "rlds", pipe, fmt="rlds", executor=executor)
    result.steps["publish_rlds"] = rep.summary()
    say(f"    {rep.episodes} RLDS episodes, {rep.frames} steps -> {out / 'rlds'} "
        f"(tfds.builder('{pipe.rlds.name}', data_dir='{out / 'rlds'}'))")

    from .policy.train import TrainConfig, train

    say(f"[7] ltdata train --image-size 160x90 --steps {train_steps} (a short CPU run: it shows the loop, not a good policy)")
    tcfg = TrainConfig(steps=train_steps, batch_size=8, val_every=0, checkpoint_every=train_steps)
    tcfg.model.image_height, tcfg.model.image_width = 90, 160
    run = train(out / "lerobot", out / "train", tcfg)
    result.steps["train"] = {"checkpoint": str(run.checkpoint), "train_loss": run.train_loss, "val_loss": run.val_loss}
    val = "n/a" if run.val_loss is None else f"{run.val_loss:.4g}"
    say(f"    train loss {run.train_loss:.4g}, validation loss {val}; checkpoint {run.checkpoint}; "
        f"curve {out / 'train' / 'learning_curve.png'}")

    from .sim.evaluate import EvalConfig, evaluate

    say("[8] ltdata eval (simulator, 2 families x 2 episodes): the oracle, then the checkpoint")
    for name, policy in (("oracle", "oracle"), ("checkpoint", str(run.checkpoint))):
        ev = evaluate(EvalConfig(policy=policy, families=("block2block", "point2block"), episodes=2, max_steps=40,
                                 workers=workers))
        for fam in ev.families:
            say(f"    {name} {fam.family}: success {fam.success_rate:.0%}, SPL {fam.spl:.2f}")
        result.steps[f"eval_{name}"] = {f.family: {"success": f.success_rate, "spl": f.spl} for f in ev.families}
    say(f"done: everything is under {out}")
    return result
