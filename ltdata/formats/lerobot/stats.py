"""LeRobot v3.0 statistics: per episode (meta/episodes) and for the dataset (meta/stats.json).

Vectors: exact float64 min/max/mean/std/quantiles. Images: per-channel value counts (exact mean
and std over every pixel), summed over episodes from the sidecar.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ...errors import InputError
from ...store import atomic_write_json
from .layout import STATS_PATH, DatasetSpec
from .reader import read_data, read_episodes, read_sidecar

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """min/max/mean/std/count/quantiles per dimension of an (n, d) array (float64 maths, exact)."""
    v = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    out = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0), "count": np.array([len(v)])}
    out.update(zip(QUANTILES, _quantiles(v, tuple(QUANTILES.values()))))
    return out


def _quantiles(v: np.ndarray, qs: tuple[float, ...]) -> np.ndarray:
    """np.quantile's default (linear) rule along axis 0 from one sort: np.quantile itself costs
    ~0.1 ms per call, which adds up over thousands of short episodes."""
    srt = np.sort(v, axis=0)
    pos = np.asarray(qs) * (len(v) - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, len(v) - 1)
    frac = (pos - lo)[:, None]
    return srt[lo] + (srt[hi] - srt[lo]) * frac


def image_hist(rgb: np.ndarray) -> np.ndarray:
    """(3, 256) per-channel value counts of one HxWx3 uint8 frame."""
    planar = np.ascontiguousarray(rgb.reshape(-1, 3).T)  # bincount runs faster on contiguous rows
    return np.stack([np.bincount(planar[c], minlength=256) for c in range(3)]).astype(np.int64)


def hist_stats(hist: np.ndarray, n_frames: int) -> dict[str, np.ndarray]:
    """Image stats per channel in [0, 1], shape (3, 1, 1), from exact value counts.

    Mean and std are exact over every pixel; quantiles are the lower inverse CDF of the counts.
    """
    values = np.arange(256, dtype=np.float64) / 255.0
    total = hist.sum(1, keepdims=True).astype(np.float64)
    mean = (hist * values).sum(1) / total[:, 0]
    var = (hist * (values[None, :] - mean[:, None]) ** 2).sum(1) / total[:, 0]
    cdf = np.cumsum(hist, 1) / total
    out = {
        "min": values[np.argmax(hist > 0, 1)],
        "max": values[255 - np.argmax(hist[:, ::-1] > 0, 1)],
        "mean": mean,
        "std": np.sqrt(var),
    }
    for name, q in QUANTILES.items():
        out[name] = values[np.argmax(cdf >= q - 1e-12, 1)]
    out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([n_frames])
    return out


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, Any]]:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


def aggregate_stats(root: Path, spec: DatasetSpec) -> dict[str, dict[str, np.ndarray]]:
    """Dataset stats: exact for every non-video feature (read back from data/); images from the
    summed value counts in the sidecar when every episode has them, else count-weighted."""
    data = read_data(root)
    out: dict[str, dict[str, np.ndarray]] = {}
    for key, ft in spec.all_features().items():
        if ft["dtype"] == "video":
            continue
        col = data.column(key)
        nested = pa.types.is_fixed_size_list(col.type)
        values = np.stack(col.to_numpy(zero_copy_only=False)) if nested else col.to_numpy()
        out[key] = vector_stats(values.reshape(len(values), -1))
    side = read_sidecar(root)
    eps = read_episodes(root)
    for key in spec.video_keys:
        hists = [json.loads(h).get(key) for h in side.column("image_hists").to_pylist()] if side is not None else []
        if side is not None and len(hists) == eps.num_rows and all(h is not None for h in hists):
            out[key] = hist_stats(np.sum([np.asarray(h) for h in hists], 0), int(data.num_rows))
        else:
            out[key] = _weighted_image_stats(eps, key)
    return out


def _weighted_image_stats(eps: pa.Table, key: str) -> dict[str, np.ndarray]:
    """Per-episode image stats combined (exact mean/std; quantiles count-weighted averages)."""
    counts = np.array([c[0] for c in eps.column(f"stats/{key}/count").to_pylist()], np.float64)
    get = {s: np.array(eps.column(f"stats/{key}/{s}").to_pylist(), np.float64)
           for s in ("min", "max", "mean", "std", *QUANTILES)}
    w = counts[:, None, None, None] / counts.sum()
    mean = (get["mean"] * w).sum(0)
    var = ((get["std"] ** 2 + (get["mean"] - mean) ** 2) * w).sum(0)
    out = {"min": get["min"].min(0), "max": get["max"].max(0), "mean": mean, "std": np.sqrt(var),
           "count": np.array([int(counts.sum())])}
    for q in QUANTILES:
        out[q] = (get[q] * w).sum(0)
    return out


def write_stats(root: Path, stats: dict[str, dict[str, np.ndarray]]) -> None:
    """meta/stats.json; refuses NaN/inf (JSON would carry them as NaN/Infinity, and loaders normalize with them)."""
    for key, d in stats.items():
        for name, value in d.items():
            if not np.all(np.isfinite(np.asarray(value, dtype=np.float64))):
                raise InputError(f"{root}: {key} {name} is not finite ({np.asarray(value).tolist()!r:.80}); "
                                 "the data holds NaN or inf values")
    atomic_write_json(root / STATS_PATH, _jsonable(stats))
