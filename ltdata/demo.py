"""The end-to-end demo on built-in simulated data (the README's main job).

raw episodes -> ingest (latency auto) -> relabel-join -> stats -> publish LeRobot + RLDS -> validate
-> a short LAVA training run -> a small simulator evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .config import apply_overrides, load_pipeline
from .executor import LocalExecutor
from .sources.synthetic import generate_corpus
from .stages.ingest import ingest


@dataclass
class DemoResult:
    out: Path
    steps: dict[str, Any] = field(default_factory=dict)


def run_demo(out: str | Path, *, episodes: int = 3, duration_s: float = 20.0, workers: int = 1,
             say: Callable[[str], None] = print) -> DemoResult:
    out = Path(out)
    raw = out / "raw"
    result = DemoResult(out)
    executor = LocalExecutor(workers)

    say(f"[1] generating {episodes} synthetic raw episode(s) of {duration_s:g} s in {raw}")
    # One robot and camera: one true latency (95 ms), which ingest has to find.
    truths = generate_corpus(raw, episodes, latency_range=(0.095, 0.095), duration_s=duration_s, width=640, height=360,
                             bit_rate=1_000_000)
    pipe = apply_overrides(load_pipeline("language_table_real"), {"camera.latency": "auto"})

    say("[2] ltdata ingest --camera-latency auto")
    report = ingest(raw, out / "store", pipe, executor=executor)
    result.steps["ingest"] = report.summary()
    from .store import Store

    store = Store.open(out / "store")
    for ep, truth in zip(store.episodes().to_pylist(), truths):
        say(f"    {ep['episode_id']}: {ep['n_steps']} steps in {ep['n_runs']} run(s), latency "
            f"{ep['latency_s'] * 1e3:.1f} ms ({ep['latency_method']}; true {truth.latency_s * 1e3:.1f} ms)")
    say(f"    QA pictures: {store.root}/episodes/*/sync_qa.png")

    from .labels.synthetic import generate_labels, write_labels
    from .stages.relabel_join import relabel_join
    from .stats import compute_stats, stats_png

    say("[3] ltdata relabel-join (synthetic hindsight labels, two annotators, a few bad rows)")
    labels = write_labels(out / "labels" / "batch0.csv", generate_labels(dict(zip(store.episode_ids(), truths))))
    rj = relabel_join(store.root, [labels], pipe.labels)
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

    from .sim.evaluate import EvalConfig, evaluate

    say("[7] ltdata eval --policy oracle (simulator, 2 families x 2 episodes)")
    ev = evaluate(EvalConfig(policy="oracle", families=("block2block", "point2block"), episodes=2, max_steps=100,
                             workers=workers))
    for fam in ev.families:
        say(f"    {fam.family}: success {fam.success_rate:.0%}, SPL {fam.spl:.2f}")
    result.steps["eval"] = {f.family: {"success": f.success_rate, "spl": f.spl} for f in ev.families}
    return result
