"""The end-to-end demo on built-in simulated data (the README's main job).

Each stage that lands extends this flow; today: generate raw episodes -> ingest (latency auto).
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


def run_demo(out: str | Path, *, episodes: int = 3, duration_s: float = 8.0, workers: int = 1,
             say: Callable[[str], None] = print) -> DemoResult:
    out = Path(out)
    raw = out / "raw"
    result = DemoResult(out)
    say(f"[1] generating {episodes} synthetic raw episode(s) of {duration_s:g} s in {raw}")
    truths = generate_corpus(raw, episodes, latency_range=(0.05, 0.15), duration_s=duration_s)
    pipe = apply_overrides(load_pipeline("language_table_real"),
                           {"camera.latency": "auto", "camera.width": 320, "camera.height": 180})
    say("[2] ltdata ingest --camera-latency auto")
    report = ingest(raw, out / "store", pipe, executor=LocalExecutor(workers))
    result.steps["ingest"] = report.summary()
    from .store import Store

    store = Store.open(out / "store")
    eps = store.episodes().to_pylist()
    for ep, truth in zip(eps, truths):
        say(f"    {ep['episode_id']}: {ep['n_steps']} steps in {ep['n_runs']} run(s), latency "
            f"{ep['latency_s'] * 1e3:.1f} ms ({ep['latency_method']}; true {truth.latency_s * 1e3:.1f} ms)")
    say(f"    store: {store.root}  (QA pictures: {store.root}/episodes/*/sync_qa.png)")
    return result
