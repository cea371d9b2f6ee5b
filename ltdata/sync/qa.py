"""Sync QA pictures: where frames sat relative to their ticks, which camera latency was used and why,
and (with `auto`) the latency fit curve."""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Any

import numpy as np

from .align import Aligned


def latency_caption(camera: str, choice: Any) -> str:
    """One line per camera: the latency used, how it was chosen, and why."""
    stderr = f" +- {choice.stderr_s * 1e3:.1f} ms" if choice.stderr_s else ""
    return f"{camera}: {choice.latency_s * 1e3:.1f} ms{stderr} ({choice.method}): {choice.why}"


def sync_qa_png(path: Path, episode_id: str, aligned: Aligned, latencies: dict[str, Any], curves: dict[str, Any] | None,
                frame_period_ms: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cams = list(aligned.offset_ns)
    with_curve = bool(curves) and any((curves.get(c) or {}).get("lags_s") for c in cams)
    fig, axes = plt.subplots(1, 2 if with_curve else 1, figsize=(10 if with_curve else 5.5, 3.9), squeeze=False)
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
            curve = (curves or {}).get(cam) or {}
            if not curve.get("lags_s"):
                continue
            ax.plot(np.asarray(curve["lags_s"]) * 1e3, curve["fit"], label=cam)
            if curve.get("estimate_s") is not None:
                ax.axvline(curve["estimate_s"] * 1e3, ls=":", color="grey")
            ax.axvline(latencies[cam].latency_s * 1e3, ls="--", color="k")
        ax.set_xlabel("lag (ms); dashed: used, dotted: own estimate")
        ax.set_ylabel("R^2 of the lagged robot motion")
        ax.set_title("camera latency")
    caption = "\n".join(textwrap.fill(latency_caption(cam, latencies[cam]), 150) for cam in cams if cam in latencies)
    fig.text(0.01, 0.01, "latency used: " + caption, fontsize=6.5, va="bottom", wrap=True)
    fig.tight_layout(rect=(0, 0.05 + 0.03 * caption.count("\n"), 1, 1))
    fig.savefig(path, dpi=80, metadata={"Software": None})
    plt.close(fig)
