"""Oracle demonstrations all the way to a published dataset, for checks that need one (replay,
memorisation, learning): collect --sim --policy oracle -> ingest -> relabel-join -> publish LeRobot,
each stage as its command runs it (resumed when up to date)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..executor import Executor, LocalExecutor
from .collect import LABELS_DIR, RAW_DIR
from .oracle_collect import OracleCollectConfig, collect_oracle


def oracle_dataset(workdir: str | Path, cfg: OracleCollectConfig, *, latency: float | str = "auto",
                   executor: Executor | None = None, overrides: dict[str, Any] | None = None) -> Path:
    """`workdir`/sim (raw + labels), /store and /lerobot (returned) under the `language_table_sim`
    pipeline with `camera.latency = latency` and any further pipeline `overrides`."""
    from ..config import apply_overrides, load_pipeline
    from ..stages.ingest import ingest
    from ..stages.publish import publish
    from ..stages.relabel_join import relabel_join

    w = Path(workdir)
    ex = executor or LocalExecutor(1)
    collect_oracle(w / "sim", cfg, executor=ex)
    pipe = apply_overrides(load_pipeline("language_table_sim"), {"camera.latency": latency, **(overrides or {})})
    ingest(w / "sim" / RAW_DIR, w / "store", pipe, executor=ex, qa_plots=False)
    relabel_join(w / "store", sorted((w / "sim" / LABELS_DIR).glob("*.csv")), pipe)
    publish(w / "store", w / "lerobot", pipe, executor=ex)
    return w / "lerobot"
