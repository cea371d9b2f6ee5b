"""Ingest's latency pre-pass (``camera.latency = "auto"``) and the choice of each camera's latency.

The pre-pass decodes each camera once at low resolution and cross-correlates image motion with the
robot's motion (`ltdata.sync.latency`); estimates are cached in the store by fingerprint. The choice:
an episode's own estimate when confident, else the aggregate of the confident estimates of the same
robot and camera when that is tight enough, else the configured default (a `latency_fallback` reject).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Pipeline
from ..errors import RejectError
from ..executor import task_resources
from ..sources.raw import read_manifest
from ..store import Store, atomic_write_json, fingerprint
from ..sync.latency import LatencyEstimate, estimate_latency, motion_energy
from .ingest_read import CameraInput, EpisodeInput, input_hashes, read_episode


def _estimate_camera(ep: EpisodeInput, cam: CameraInput, pipeline: Pipeline) -> LatencyEstimate:
    cfg = pipeline.latency_estimation
    motion = motion_energy(cam.spec.path, cam.video.pts, cam.clock.clock_ns, cam.clock.slots, cfg)
    return estimate_latency(motion, ep.robot.time_ns, ep.robot.effector, cam.clock.period_ns / 1e9, cfg)


@dataclass(frozen=True)
class LatencyTask:
    episode_dir: Path
    pipeline: Pipeline
    store_root: Path


@task_resources(num_cpus=1, memory_mb=1024)  # decode at the motion-energy width, one episode's tables (docs/scale.md)
def latency_prepass(task: LatencyTask) -> dict[str, Any]:
    """Estimate (or reuse the cached estimate of) each camera's latency for one raw episode."""
    try:
        raw = read_manifest(task.episode_dir, task.pipeline.inputs)
    except RejectError:
        return {}
    pipe = task.pipeline.to_dict()
    fp = fingerprint({k: pipe[k] for k in ("latency_estimation", "camera", "robot_log")}, input_hashes(raw))
    cache = Store(task.store_root).latency_cache_path(raw.episode_id)
    if cache.exists():
        cached = json.loads(cache.read_text())
        if cached.get("fingerprint") == fp:
            return {**cached, "raw_dir": str(task.episode_dir)}
    try:
        ep = read_episode(task.episode_dir, task.pipeline, raw)
        cams = {}
        curves = {}
        for cam in ep.cameras:
            if cam.spec.latency_ms is not None:
                continue  # the manifest gives this camera's latency: nothing to estimate
            est = _estimate_camera(ep, cam, task.pipeline)
            cams[cam.spec.name] = est.summary()
            curves[cam.spec.name] = {"lags_s": est.lags_s.tolist(), "fit": est.fit.tolist(),
                                     "estimate_s": cams[cam.spec.name]["latency_s"]}
    except RejectError:
        return {}  # the sync pass reports the problem
    result = {"episode_id": raw.episode_id, "robot_id": raw.robot_id, "fingerprint": fp, "cameras": cams,
              "curves": curves}
    atomic_write_json(cache, result)
    return {**result, "raw_dir": str(task.episode_dir)}


@dataclass(frozen=True)
class LatencyChoice:
    latency_s: float
    method: str  # configured | manifest | estimated | aggregate | fallback
    why: str = ""  # in words: the run summary and the QA picture say it
    stderr_s: float | None = None  # of the latency used (estimated, aggregate)
    estimate_s: float | None = None  # the episode's own estimate, even when not used
    estimate_stderr_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"latency_s": self.latency_s, "method": self.method, "why": self.why, "stderr_s": self.stderr_s,
                "estimate_s": self.estimate_s, "estimate_stderr_s": self.estimate_stderr_s}


def aggregate_latency(pool: list[tuple[float, float]]) -> tuple[float, float]:
    """Inverse-variance weighted mean of confident estimates and its standard error, widened by the
    Birge ratio when they scatter more than their own errors allow (they then hardly share one latency)."""
    values = np.array([v for v, _ in pool])
    weights = 1.0 / np.array([se for _, se in pool]) ** 2
    mean = float((weights * values).sum() / weights.sum())
    stderr = float(1.0 / np.sqrt(weights.sum()))
    if len(pool) > 1:
        stderr *= float(np.sqrt(max(1.0, (weights * (values - mean) ** 2).sum() / (len(pool) - 1))))
    return mean, stderr


def choose_latencies(estimates: list[dict[str, Any]], default_s: float,
                     max_stderr_s: float) -> dict[str, dict[str, LatencyChoice]]:
    """Per episode and camera: its own estimate when confident; else the aggregate of the confident
    estimates of the same robot and camera when its standard error is at most `max_stderr_s`; else
    the default (method `fallback`). Nothing replaces a confident own estimate, and estimates that
    are not confident never enter an aggregate."""
    pools: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for est in estimates:
        for cam, e in est.get("cameras", {}).items():
            if e["confident"]:
                pools.setdefault((est["robot_id"], cam), []).append((e["latency_s"], e["stderr_s"]))
    aggregates = {key: aggregate_latency(pool) for key, pool in pools.items()}
    choice: dict[str, dict[str, LatencyChoice]] = {}
    for est in estimates:
        per_cam = {}
        for cam, e in est.get("cameras", {}).items():
            own, own_se = e["latency_s"], e["stderr_s"]
            if e["confident"]:
                per_cam[cam] = LatencyChoice(own, "estimated", f"own estimate: {e['why']}", own_se, own, own_se)
                continue
            robot = est["robot_id"] or "(no robot_id)"
            agg = aggregates.get((est["robot_id"], cam))
            if agg is not None and agg[1] <= max_stderr_s:
                n = len(pools[(est["robot_id"], cam)])
                why = (f"own estimate not confident ({e['why']}); aggregate of {n} confident episode(s) of robot "
                       f"{robot} camera {cam}, standard error {agg[1] * 1e3:.1f} ms")
                per_cam[cam] = LatencyChoice(agg[0], "aggregate", why, agg[1], own, own_se)
            else:
                pooled = (f"the aggregate of robot {robot} camera {cam} has a standard error of {agg[1] * 1e3:.1f} ms"
                          if agg is not None else f"no confident episode of robot {robot} camera {cam}")
                why = f"own estimate not confident ({e['why']}) and {pooled}: the configured default"
                per_cam[cam] = LatencyChoice(default_s, "fallback", why, None, own, own_se)
        choice[est["episode_id"]] = per_cam
    return choice
