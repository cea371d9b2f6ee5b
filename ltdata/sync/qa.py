"""Sync QA pictures: where frames sat relative to their ticks, and the latency correlation."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .align import Aligned


def sync_qa_png(path: Path, episode_id: str, aligned: Aligned, latencies: dict[str, Any], curves: dict[str, Any] | None,
                frame_period_ms: float) -> None:
    from matplotlib.figure import Figure  # no pyplot: never touches the caller's backend (notebooks)

    cams = list(aligned.offset_ns)
    with_curve = bool(curves) and any(curves.get(c, {}).get("lags_s") for c in cams)
    fig = Figure(figsize=(10 if with_curve else 5.5, 3.4))
    axes = fig.subplots(1, 2 if with_curve else 1, squeeze=False)
    ax = axes[0, 0]
    all_ms = np.concatenate([aligned.offset_ns[c] for c in cams]) / 1e6 if cams else np.zeros(1)
    bins = np.linspace(min(0.0, all_ms.min()), max(frame_period_ms, all_ms.max()), 41)
    for cam in cams:
        off_ms = aligned.offset_ns[cam] / 1e6
        for r in range(aligned.n_runs):
            sel = aligned.run == r
            ax.hist(off_ms[sel], bins=bins, alpha=0.6, label=f"{cam} run {r} ({int(sel.sum())} steps)")
    ax.set_xlabel("tick - frame capture time (ms)")
    ax.set_ylabel("steps")
    ax.set_title(f"{episode_id}: frame-to-tick offsets")
    if aligned.n_runs <= 8:
        ax.legend(fontsize=7)
    if with_curve:
        ax = axes[0, 1]
        for cam in cams:
            curve = curves.get(cam) or {}
            if not curve.get("lags_s"):
                continue
            lags = np.asarray(curve["lags_s"]) * 1e3
            ax.plot(lags, curve["corr"], label=cam)
            lat = latencies[cam]
            ax.axvline(lat.latency_s * 1e3, ls="--", color="k")
            ax.text(lat.latency_s * 1e3, ax.get_ylim()[1] * 0.95, f" {lat.latency_s * 1e3:.1f} ms ({lat.method})", fontsize=8)
        ax.set_xlabel("lag (ms)")
        ax.set_ylabel("corr(speed, motion energy)")
        ax.set_title("camera latency")
    fig.tight_layout()
    fig.savefig(path, dpi=80, metadata={"Software": None})
