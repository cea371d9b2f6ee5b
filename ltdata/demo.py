"""The end-to-end demo on built-in simulated data (the README's main job).

collect --sim -> ingest (latency auto) -> relabel-join -> stats -> publish LeRobot + RLDS -> validate
-> a short LAVA training run -> evaluation of the oracle and of that checkpoint in the simulator.
Everything runs at the simulator's 10 Hz control rate, so the trained policy can be evaluated.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import apply_overrides, load_pipeline
from .executor import LocalExecutor
from .stages.ingest import ingest
from .store import SYNC_QA, Store


@dataclass
class DemoResult:
    out: Path
    steps: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Demo:
    """What the demo's steps share: where it writes, the sink for its lines, the pipeline and the store."""

    out: Path
    result: DemoResult
    executor: LocalExecutor
    say: Callable[[str], None]
    workers: int
    pipe: Any = None
    store: Store | None = None


LATENCY_S = 0.095  # the simulated camera's true latency (ingest estimates it)


def run_demo(out: str | Path, *, minutes: float = 1.0, episode_minutes: float = 0.5, train_steps: int = 15,
             workers: int = 2, say: Callable[[str], None] = print) -> DemoResult:
    out = Path(out)
    start = time.perf_counter()

    def timed(line: str) -> None:  # the same sink, with the elapsed time on stage lines
        say(f"{line}  ({time.perf_counter() - start:.0f} s)" if line.startswith("[") else line)

    demo = _Demo(out, DemoResult(out), LocalExecutor(workers), timed, workers)
    raw = _collect(demo, minutes, episode_minutes)
    _ingest(demo, raw)
    _relabel_and_stats(demo)
    _publish(demo)
    checkpoint = _train(demo, train_steps)
    _evaluate(demo, checkpoint)
    timed(f"done: everything is under {out}")
    return demo.result


def _collect(demo: _Demo, minutes: float, episode_minutes: float) -> Path:
    from .sim.collect import RAW_DIR, CollectConfig, collect

    demo.say(f"[1] ltdata collect --sim: {minutes:g} simulated minute(s) of play, true camera latency "
             f"{LATENCY_S * 1e3:.0f} ms")
    config = CollectConfig(minutes=minutes, episode_minutes=episode_minutes, latency_s=LATENCY_S, seed=0)
    collected = collect(demo.out / "sim", config, executor=demo.executor)
    demo.result.steps["collect"] = collected.summary()
    return demo.out / "sim" / RAW_DIR


def _ingest(demo: _Demo, raw: Path) -> None:
    from .sim.collect import CollectTruth

    demo.pipe = apply_overrides(load_pipeline("language_table_sim"), {"camera.latency": "auto"})
    demo.say("[2] ltdata ingest --pipeline language_table_sim --camera-latency auto")
    report = ingest(raw, demo.out / "store", demo.pipe, executor=demo.executor)
    demo.result.steps["ingest"] = report.summary()
    store = demo.store = Store.open(demo.out / "store")
    for ep in store.episodes().to_pylist():
        truth = CollectTruth.load(raw / ep["episode_id"])
        demo.say(f"    {ep['episode_id']}: {ep['n_steps']} steps in {ep['n_runs']} run(s), latency "
                 f"{ep['latency_s'] * 1e3:.1f} ms ({ep['latency_method']}; true {truth.latency_s * 1e3:.1f} ms)")
    demo.say(f"    QA pictures: {store.episodes_dir}/*/{SYNC_QA}")


def _relabel_and_stats(demo: _Demo) -> None:
    from .sim.collect import LABELS_DIR
    from .stages.relabel_join import relabel_join
    from .stats import compute_stats, stats_png

    store = demo.store
    demo.say("[3] ltdata relabel-join (the collector's hindsight labels, some noisy)")
    rj = relabel_join(store.root, sorted((demo.out / "sim" / LABELS_DIR).glob("*.csv")), demo.pipe)
    demo.result.steps["relabel_join"] = rj.summary()
    demo.say(f"    {rj.segments} segment(s) from {rj.labels_read} label(s); merged duplicates {rj.merged_duplicates}, "
             f"split at gaps {rj.split_labels}, rejects {len(rj.rejects)} (reasons in {store.rejects_path})")
    st = compute_stats(store)
    demo.result.steps["stats"] = st.to_dict()
    demo.say(f"[4] ltdata stats: {st.demonstrations} demos, {st.unique_instructions} unique instructions, "
             f"instruction/collect hours {100 * st.demo_over_collect:.1f} % "
             f"(union {100 * st.union_over_collect:.1f} %) -> {stats_png(store, store.root / 'stats.png')}")


def _publish(demo: _Demo) -> None:
    from .formats.lerobot import validate
    from .stages.publish import publish

    out, store, pipe = demo.out, demo.store, demo.pipe
    demo.say("[5] ltdata publish --format lerobot, then ltdata validate")
    rep = publish(store.root, out / "lerobot", pipe, executor=demo.executor)
    demo.result.steps["publish_lerobot"] = rep.summary()
    violations = validate(out / "lerobot")
    demo.say(f"    {rep.episodes} LeRobot episodes, {rep.frames} frames, {rep.tasks} tasks -> {out / 'lerobot'} "
             f"(validate: {len(violations)} violation(s); open with ltdata.load or LeRobotDataset)")
    demo.say("[6] ltdata publish --format rlds")
    rep = publish(store.root, out / "rlds", pipe, fmt="rlds", executor=demo.executor)
    demo.result.steps["publish_rlds"] = rep.summary()
    demo.say(f"    {rep.episodes} RLDS episodes, {rep.frames} steps -> {out / 'rlds'} "
             f"(tfds.builder('{pipe.rlds.name}', data_dir='{out / 'rlds'}'))")


def _train(demo: _Demo, train_steps: int) -> Path:
    from .policy.train import TrainConfig, train

    demo.say(f"[7] ltdata train --image-size 160x90 --steps {train_steps} (a short CPU run: it shows the loop, "
             "not a good policy)")
    tcfg = TrainConfig(steps=train_steps, batch_size=8, val_every=0, checkpoint_every=train_steps)
    tcfg.model.image_height, tcfg.model.image_width = 90, 160
    run = train(demo.out / "lerobot", demo.out / "train", tcfg)
    demo.result.steps["train"] = {"checkpoint": str(run.checkpoint), "train_loss": run.train_loss,
                                  "val_loss": run.val_loss}
    val = "n/a" if run.val_loss is None else f"{run.val_loss:.4g}"
    demo.say(f"    train loss {run.train_loss:.4g}, validation loss {val}; checkpoint {run.checkpoint}; "
             f"curve {demo.out / 'train' / 'learning_curve.png'}")
    return run.checkpoint


def _evaluate(demo: _Demo, checkpoint: Path) -> None:
    from .sim.evaluate import EvalConfig, evaluate

    demo.say("[8] ltdata eval (simulator, 2 families x 2 episodes): the oracle, then the checkpoint")
    for name, policy in (("oracle", "oracle"), ("checkpoint", str(checkpoint))):
        ev = evaluate(EvalConfig(policy=policy, families=("block2block", "point2block"), episodes=2, max_steps=40,
                                 workers=demo.workers))
        for fam in ev.families:
            demo.say(f"    {name} {fam.family}: success {fam.success_rate:.0%}, SPL {fam.spl:.2f}")
        demo.result.steps[f"eval_{name}"] = {f.family: {"success": f.success_rate, "spl": f.spl} for f in ev.families}
