"""`ltdata stats`: the paper's data table (Interactive Language, Table 1) for a store.

Demonstrations are the rows of the segments table (exact duplicates were merged there). The
paper's "instruction hours / collect hours" (18.06 %) is the sum of demonstration hours over
collect hours, overlapping segments counted each time; the union coverage (each step counted
once) is reported beside it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from .store import Store


@dataclass
class DataStats:
    episodes: int
    collect_hours: float
    mean_episode_min: float
    demonstrations: int
    labels_with_duplicates: int
    unique_instructions: int
    mean_demo_s: float
    demo_hours: float
    demo_over_collect: float  # the paper's ratio (overlaps counted each time)
    union_hours: float
    union_over_collect: float
    annotators: int
    per_annotator: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def rows(self) -> list[tuple[str, str]]:
        """The table as (quantity, value) lines, in the paper's order."""
        return [
            ("episodes", f"{self.episodes:,}"),
            ("collect hours", f"{self.collect_hours:,.3f}"),
            ("average episode length", f"{self.mean_episode_min:.2f} min"),
            ("relabeled demonstrations", f"{self.demonstrations:,}"),
            ("unique instructions", f"{self.unique_instructions:,}"),
            ("average demonstration length", f"{self.mean_demo_s:.2f} s"),
            ("demonstration hours", f"{self.demo_hours:,.3f}"),
            ("instruction hours / collect hours", f"{100 * self.demo_over_collect:.2f} %"),
            ("union coverage / collect hours", f"{100 * self.union_over_collect:.2f} %"),
            ("annotators", f"{self.annotators:,}"),
        ]


def union_steps(segments: pa.Table) -> int:
    """Steps covered by at least one segment (each step once)."""
    if segments.num_rows == 0:
        return 0
    groups = pc.binary_join_element_wise(segments.column("episode_id"), pc.cast(segments.column("run"), pa.string()),
                                         "/")
    code = groups.combine_chunks().dictionary_encode().indices.to_numpy()
    s = segments.column("first_step").to_numpy()
    e = segments.column("last_step").to_numpy()
    span = np.zeros(int(code.max()) + 1, np.int64)
    np.maximum.at(span, code, e + 2)
    offset = np.concatenate([[0], np.cumsum(span)[:-1]])
    s, e = s + offset[code], e + offset[code]
    order = np.argsort(s, kind="stable")
    s, e = s[order], e[order]
    cm = np.maximum.accumulate(e)
    prev = np.concatenate([[np.iinfo(np.int64).min // 2], cm[:-1]])
    return int(np.maximum(0, cm - np.maximum(prev, s - 1)).sum())


def compute_stats(store: Store) -> DataStats:
    episodes = store.episodes()
    period_s = 1.0 / store.control_rate_hz
    collect_h = float(pc.sum(episodes.column("duration_s")).as_py() or 0.0) / 3600.0
    n_eps = episodes.num_rows
    seg = store.segments()
    if seg is None or seg.num_rows == 0:
        return DataStats(n_eps, collect_h, 60 * collect_h / max(n_eps, 1), 0, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, {})
    n_steps = seg.column("n_steps").to_numpy()
    demo_h = float(n_steps.sum()) * period_s / 3600.0
    union_h = union_steps(seg) * period_s / 3600.0
    annot = seg.column("annotator").fill_null("(none)")
    counts = pc.value_counts(annot.combine_chunks())
    per = {c["values"].as_py(): int(c["counts"].as_py()) for c in counts}
    named = [a for a in per if a != "(none)"]
    return DataStats(
        episodes=n_eps,
        collect_hours=collect_h,
        mean_episode_min=60 * collect_h / max(n_eps, 1),
        demonstrations=seg.num_rows,
        labels_with_duplicates=int(pc.sum(seg.column("count")).as_py()),
        unique_instructions=int(pc.count_distinct(seg.column("instruction")).as_py()),
        mean_demo_s=float(n_steps.mean()) * period_s,
        demo_hours=demo_h,
        demo_over_collect=demo_h / collect_h if collect_h else 0.0,
        union_hours=union_h,
        union_over_collect=union_h / collect_h if collect_h else 0.0,
        annotators=len(named),
        per_annotator=dict(sorted(per.items(), key=lambda kv: -kv[1])),
    )


def stats_png(store: Store, path: Path) -> Path:
    """Histograms of demonstration lengths (s) and instruction lengths (words)."""
    from matplotlib.figure import Figure  # no pyplot: never touches the caller's backend (notebooks)

    seg = store.segments()
    fig = Figure(figsize=(10, 3.6))
    axes = fig.subplots(1, 2)
    if seg is not None and seg.num_rows:
        secs = seg.column("n_steps").to_numpy() / store.control_rate_hz
        words = pc.list_value_length(pc.utf8_split_whitespace(seg.column("instruction"))).to_numpy(zero_copy_only=False)
        axes[0].hist(secs, bins=min(50, max(5, int(np.sqrt(secs.size)))), color="#4a7ab5")
        axes[1].hist(words, bins=np.arange(0.5, words.max() + 1.5), color="#b5884a")
        axes[0].axvline(secs.mean(), color="k", ls="--", lw=1, label=f"mean {secs.mean():.2f} s")
        axes[0].legend()
    axes[0].set(title="demonstration length", xlabel="seconds", ylabel="demonstrations")
    axes[1].set(title="instruction length", xlabel="words", ylabel="demonstrations")
    fig.suptitle(f"{store.root.name}: {0 if seg is None else seg.num_rows:,} demonstrations")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


