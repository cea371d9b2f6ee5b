"""`ltdata ingest`: raw collect episodes -> synced control-rate steps in the store.

Per episode (a pure function of inputs and config, run by the executor): read the manifest and
robot log, demux every video for its PTS (no pixels), fit each camera's frame clock
(`ingest_read`), place frames at capture = clock - latency, align on the tick grid, and write the
episode directory atomically. With ``camera.latency = "auto"`` a pre-pass (`ingest_latency`)
decodes each camera once at low resolution to estimate the latency (cached in the store);
per-episode estimates that are not confident fall back to the median of the confident ones of the
same robot and camera, then to the configured default. A final step merges episode rows, runs and
rejects. The driver runs in named phases: plan (discover and screen), latency, sync, merge, report.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ..config import Pipeline
from ..errors import InputError, RejectError, StrictError
from ..executor import Executor, LocalExecutor, task_resources
from ..labels.timeline import write_episode_timeline
from ..progress import Progress, report
from ..schema import NS_PER_S, Reason, Reject, Stage
from ..sources.raw import CameraSpec, RawEpisode, discover_episodes, read_manifest, screen_episodes
from ..store import (
    LATENCY_DIR,
    EpisodeFiles,
    FrameSource,
    Store,
    StoreInfo,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_parquet,
    fingerprint,
    remove_leftover_dirs,
    with_store_lock,
)
from ..sync.align import Aligned, CameraTiming, StreamTiming, align
from .ingest_latency import LatencyChoice, LatencyTask, aggregate_latency, choose_latencies, latency_prepass
from .ingest_read import EpisodeInput, input_hashes, read_episode
from .ingest_tables import EPISODE_TABLE_SCHEMA, RUN_TABLE_SCHEMA, frame_table, run_rows, steps_table

__all__ = ["EPISODE_TABLE_SCHEMA", "LATENCY_DIR", "RUN_TABLE_SCHEMA", "IngestReport", "LatencyChoice",
           "aggregate_latency", "choose_latencies", "ingest", "run_rows", "steps_table"]

STAGE = Stage.INGEST
# Per-episode tables are small and read whole: dictionary pages and statistics only cost time.
EPISODE_PARQUET = {"use_dictionary": False, "write_statistics": False}


# ---------------------------------------------------------------------------- sync one episode


@dataclass(frozen=True)
class SyncTask:
    episode_dir: Path
    pipeline: Pipeline
    store_root: Path
    latencies: dict[str, LatencyChoice] | None  # None: the configured latency
    qa_plots: bool
    curves: dict[str, Any] | None  # the latency correlation curve per camera, for the QA picture
    config_digest: str  # fingerprint of the pipeline, computed once per ingest


@task_resources(num_cpus=1, memory_mb=1024)  # one episode's tables and a frame at a time (docs/scale.md)
def sync_episode(task: SyncTask) -> dict[str, Any]:
    """Ingest one raw episode; returns its merge record (also saved for resumes)."""
    store = Store(task.store_root)
    key = task.episode_dir.name
    try:
        raw = read_manifest(task.episode_dir, task.pipeline.inputs)
        key = raw.episode_id
        lat_cfg = {c: v.to_dict() for c, v in (task.latencies or {}).items()}
        fp = fingerprint({"pipeline": task.config_digest, "latency": lat_cfg, "qa": task.qa_plots}, input_hashes(raw))
    except RejectError as exc:
        return {"key": key, "status": "rejected", "rejects": [exc.reject.to_dict()], "fingerprint": None,
                "resumed": False}

    result_path = store.ingest_log_path(key)
    if result_path.exists():
        prev = json.loads(result_path.read_text())
        ep_ok = prev.get("status") != "ok" or store.episode_files(key).meta.exists()
        if prev.get("fingerprint") == fp and prev.get("raw_dir") == str(task.episode_dir) and ep_ok:
            return {**prev, "resumed": True}

    try:
        record = _sync(task, raw, fp)
    except RejectError as exc:
        record = {"key": key, "episode_id": raw.episode_id, "raw_dir": str(task.episode_dir), "status": "rejected",
                  "rejects": [exc.reject.to_dict()], "fingerprint": fp}
        store.discard_episode(key)  # a version ingested earlier is stale now
    atomic_write_bytes(result_path, json.dumps(record, separators=(",", ":")).encode())
    return {**record, "resumed": False}


def _sync_failed(task: SyncTask, episode_id: str, why: str) -> dict[str, Any]:
    """A sync task stopped at its time limit, or whose worker died: a `timeout` reject, nothing of it kept."""
    store = Store(task.store_root)
    store.discard_episode(episode_id, leftovers=True)
    store.ingest_log_path(episode_id).unlink(missing_ok=True)  # a re-run tries it again
    reject = Reject(STAGE, str(task.episode_dir / "manifest.json"), "", Reason.TIMEOUT.value,
                    f"episode {why} (inputs.episode_timeout_s = {task.pipeline.inputs.episode_timeout_s:g})")
    return {"key": episode_id, "episode_id": episode_id, "raw_dir": str(task.episode_dir), "status": "rejected",
            "rejects": [reject.to_dict()], "fingerprint": None, "resumed": False}


def _latency_for(cam: CameraSpec, task: SyncTask) -> LatencyChoice:
    """The manifest's latency for this camera, else the configured one, else what the pre-pass chose."""
    if cam.latency_ms is not None:
        return LatencyChoice(cam.latency_ms / 1e3, "manifest", "cameras[].latency_ms in the episode's manifest")
    if task.latencies is None:
        return LatencyChoice(task.pipeline.camera_latency(), "configured", "camera.latency of the pipeline")
    default = task.pipeline.camera.latency_default_s
    missing = LatencyChoice(default, "fallback", "no estimate (the pre-pass could not read the episode)")
    return task.latencies.get(cam.name, missing)


@dataclass
class SyncedEpisode:
    """One episode through the sync: what was read, the latency used per camera, the aligned steps."""

    raw: RawEpisode
    ep: EpisodeInput
    latencies: dict[str, LatencyChoice]
    aligned: Aligned
    frame_tolerance_ns: int
    runs: list[dict[str, Any]]

    def latency_ns(self, camera: str) -> int:
        return int(round(self.latencies[camera].latency_s * NS_PER_S))


def _sync(task: SyncTask, raw: RawEpisode, fp: str) -> dict[str, Any]:
    """Read, align, write the episode directory, and return its merge record."""
    ep = read_episode(task.episode_dir, task.pipeline, raw)
    latencies = {cam.spec.name: _latency_for(cam.spec, task) for cam in ep.cameras}
    synced = _align_episode(raw, ep, latencies, task.pipeline)
    rejects = list(ep.rejects) + _sync_rejects(synced)
    _write_episode(task, synced, fp)
    return _sync_record(task, synced, rejects, fp)


def _frame_tolerance_ns(pipeline: Pipeline) -> int:
    """sync.frame_tolerance_s, or (0) two frame periods, so that one dropped frame before a tick is not a gap."""
    tol_s = pipeline.sync.frame_tolerance_s
    return int(tol_s * NS_PER_S) if tol_s > 0 else int(round(2 * 1e9 / pipeline.camera.rate_hz))


def _align_episode(raw: RawEpisode, ep: EpisodeInput, latencies: dict[str, LatencyChoice],
                   pipeline: Pipeline) -> SyncedEpisode:
    """Frames at capture = clock - latency, aligned on the tick grid; streams that share no complete
    step are a reject."""
    tol = _frame_tolerance_ns(pipeline)
    lat_ns = {cam: int(round(choice.latency_s * NS_PER_S)) for cam, choice in latencies.items()}
    timings = [CameraTiming(cam.spec.name, cam.clock.clock_ns - lat_ns[cam.spec.name]) for cam in ep.cameras]
    robot = ep.robot
    lo = max([int(robot.time_ns[0])] + [int(t.capture_ns[0]) for t in timings])
    hi = min([int(robot.time_ns[-1])] + [int(t.capture_ns[-1]) for t in timings])
    if hi < lo:
        raise RejectError(STAGE, str(raw.manifest_path), "", Reason.NO_OVERLAP, _no_overlap(robot.time_ns, timings))
    streams = StreamTiming(robot.time_ns, robot.effector, robot.target, robot.extra, timings)
    aligned = align(
        streams,
        pipeline.control_period_ns,
        frame_choice=pipeline.sync.frame_choice,
        frame_tolerance_ns=tol,
        robot_gap_ns=int(pipeline.robot_log.gap_tolerance_s * NS_PER_S),
        min_run_steps=pipeline.sync.min_run_steps,
        tick_phase=pipeline.sync.tick_phase,
    )
    if aligned.n_steps == 0:
        raise RejectError(STAGE, str(raw.manifest_path), "", Reason.TOO_SHORT,
                          f"no complete {pipeline.sync.control_rate_hz:g} Hz step in the {(hi - lo) / 1e9:.3f} s "
                          "the streams share")
    return SyncedEpisode(raw, ep, latencies, aligned, tol, run_rows(raw.episode_id, aligned))


def _sync_rejects(synced: SyncedEpisode) -> list[Reject]:
    """Dropped ticks, and cameras that fell back to the default latency: data, reported."""
    where, t0 = str(synced.raw.manifest_path), int(synced.ep.robot.time_ns[0])
    rejects = []
    for d in synced.aligned.dropped:
        at = (d.time_ns - t0) / NS_PER_S  # seconds from the episode start, not epoch ns
        rejects.append(Reject(STAGE, where, f"tick {d.tick} (t={at:.3f} s)", d.reason.value, d.detail))
    for cam, choice in synced.latencies.items():
        if choice.method == "fallback":
            rejects.append(Reject(STAGE, where, f"camera {cam}", Reason.LATENCY_FALLBACK.value,
                                  f"used the default latency {choice.latency_s * 1e3:.0f} ms: {choice.why}"))
    return rejects


def _write_episode(task: SyncTask, synced: SyncedEpisode, fp: str) -> None:
    """The episode directory, whole or not at all: steps, frame tables, timeline, episode.json, QA picture."""
    raw, aligned = synced.raw, synced.aligned
    with Store(task.store_root).write_episode(raw.episode_id) as files:
        atomic_write_parquet(files.steps, steps_table(raw.episode_id, aligned), **EPISODE_PARQUET)
        for cam in synced.ep.cameras:
            frames = frame_table(cam, synced.latency_ns(cam.spec.name))
            atomic_write_parquet(files.frames(cam.spec.name), frames, **EPISODE_PARQUET)
            if cam.spec.name == raw.primary_camera.name:  # relabel-join's timeline index, built here in the workers
                write_episode_timeline(files, raw.episode_id, frames, fp)
        atomic_write_json(files.meta, _episode_meta(task, synced, fp), indent=None)
        if task.qa_plots:
            _qa_picture(files, task, synced)


def _qa_picture(files: EpisodeFiles, task: SyncTask, synced: SyncedEpisode) -> None:
    from ..sync.qa import sync_qa_png

    frame_period_ms = 1e9 / task.pipeline.camera.rate_hz / 1e6
    sync_qa_png(files.sync_qa, synced.raw.episode_id, synced.aligned, synced.latencies, task.curves, frame_period_ms)


def _episode_meta(task: SyncTask, synced: SyncedEpisode, fp: str) -> dict[str, Any]:
    """episode.json: sources, clocks, the latency used and why, counts, runs, fingerprint."""
    raw, robot, aligned = synced.raw, synced.ep.robot, synced.aligned
    cameras = {
        cam.spec.name: {
            "source": FrameSource("video", str(cam.spec.path.resolve()), cam.video.stream_index, cam.video.time_base,
                                  width=cam.video.width, height=cam.video.height).to_dict(),
            "codec": cam.video.codec,
            "n_frames": cam.video.n_frames,
            "time_unit": cam.unit,
            "clock": cam.clock.summary(),
            "latency": synced.latencies[cam.spec.name].to_dict(),
            "frame_tolerance_ns": synced.frame_tolerance_ns,
        }
        for cam in synced.ep.cameras
    }
    return {
        "episode_id": raw.episode_id,
        "raw_dir": str(task.episode_dir),
        "fingerprint": fp,
        "control_rate_hz": task.pipeline.sync.control_rate_hz,
        "tick_shift_ns": aligned.tick_shift_ns,
        "metadata": raw.metadata(),
        "primary_camera": raw.primary_camera.name,
        "robot_log": {"path": str(robot.path), "rows": int(robot.time_ns.size), "time_unit": robot.unit,
                      "extra_columns": sorted(robot.extra)},
        "cameras": cameras,
        "counts": {"grid_ticks": aligned.grid_ticks, "steps": aligned.n_steps, "runs": aligned.n_runs,
                   "dropped_steps": len(aligned.dropped)},
        "runs": synced.runs,
    }


def _sync_record(task: SyncTask, synced: SyncedEpisode, rejects: list[Reject], fp: str) -> dict[str, Any]:
    """The merge record of an ingested episode: its episodes.parquet row, runs, rejects, latencies."""
    raw, robot, aligned, latencies = synced.raw, synced.ep.robot, synced.aligned, synced.latencies
    duration_s = (int(robot.time_ns[-1]) - int(robot.time_ns[0])) / 1e9
    primary = raw.primary_camera.name
    row = {
        "episode_id": raw.episode_id,
        "robot_id": raw.robot_id,
        "operator": raw.operator,
        "raw_dir": str(task.episode_dir),
        "primary_camera": primary,
        "cameras": [c.spec.name for c in synced.ep.cameras],
        "n_steps": aligned.n_steps,
        "n_runs": aligned.n_runs,
        "start_ns": int(aligned.time_ns[0]),
        "end_ns": int(aligned.time_ns[-1]),
        "duration_s": duration_s,
        "latency_s": latencies[primary].latency_s,
        "latency_method": latencies[primary].method,
        "fingerprint": fp,
        "metadata": json.dumps(raw.metadata(), sort_keys=True),
    }
    return {"key": raw.episode_id, "episode_id": raw.episode_id, "raw_dir": str(task.episode_dir), "status": "ok",
            "fingerprint": fp, "row": row, "runs": synced.runs, "rejects": [r.to_dict() for r in rejects],
            "duration_s": duration_s, "time_unit": robot.unit,
            "latency": {cam: choice.to_dict() for cam, choice in latencies.items()}}


def _no_overlap(robot_ns: np.ndarray, timings: list[CameraTiming]) -> str:
    """Where the streams lie, in seconds from the robot log's first row (epoch nanoseconds read badly)."""
    t0 = int(robot_ns[0])

    def s(t: Any) -> str:
        return f"{(int(t) - t0) / NS_PER_S:.3f}"

    cams = ", ".join(f"{t.name} {s(t.capture_ns[0])}..{s(t.capture_ns[-1])} s" for t in timings)
    return f"robot log 0..{s(robot_ns[-1])} s and camera capture times ({cams}) do not overlap"


# ---------------------------------------------------------------------------- the stage


@dataclass
class IngestReport:
    store: Path
    episodes: int
    rejected_episodes: int
    steps: int
    hours: float
    resumed: int
    rejects: list[Reject]
    latency_methods: dict[str, int]
    time_units: dict[str, int]
    # per ingested episode and camera: the latency used, how it was chosen and why (LatencyChoice.to_dict())
    latencies: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        return {"store": str(self.store), "episodes": self.episodes, "rejected_episodes": self.rejected_episodes,
                "steps": self.steps, "hours": round(self.hours, 4), "resumed": self.resumed,
                "rejects": len(self.rejects),
                "latency_methods": self.latency_methods, "time_units": self.time_units,
                "latency_fallbacks": sum(1 for lat in self.latencies if lat["method"] == "fallback")}


@dataclass
class IngestPlan:
    """What the raw directory holds, every manifest screened before any write."""

    dirs: list[Path]  # episode directories to sync, in discovery order
    ids: dict[Path, str]  # their episode ids
    problems: list[RejectError]  # episodes refused whole before the sync (counted as rejected episodes)
    rejects: list[Reject]  # the problems' rejects, then folders that are not episodes


@with_store_lock("out")  # one writer per store: a second ingest (or relabel-join) is refused
def ingest(
    raw_dir: str | Path,
    out: str | Path,
    pipeline: Pipeline,
    *,
    executor: Executor | None = None,
    strict: bool = False,
    strict_ticks: bool = False,
    qa_plots: bool = True,
    progress: Progress | None = None,
) -> IngestReport:
    """Ingest every raw episode under `raw_dir` into the store at `out`.

    `strict`: stop at the first rejected episode (tick- and row-level drops are data, not errors);
    `strict_ticks`: stop at the first reject of any kind. Either way the episodes finished so far
    are merged first, so the store stays one that `ltdata.load` opens.
    """
    raw_dir, out = Path(raw_dir).resolve(), Path(out)
    if not raw_dir.is_dir():
        raise InputError(f"{raw_dir}: raw directory not found")
    executor = executor or LocalExecutor(1)
    executor.check_paths([raw_dir], [out])  # every worker reads the raw root and writes the store
    store = Store.create(out, StoreInfo(control_rate_hz=pipeline.sync.control_rate_hz, pipeline=pipeline.to_dict()))
    remove_leftover_dirs(store.episodes_dir)  # of a crashed run (one writer per store at a time)
    plan = _plan(raw_dir, pipeline, store, strict or strict_ticks)
    tasks = _sync_tasks(plan, pipeline, store, executor, qa_plots, progress)
    records, stop = _sync_all(tasks, plan, executor, pipeline.inputs.episode_timeout_s, strict, strict_ticks, progress)
    ok = [records[k] for k in sorted(records) if records[k]["status"] == "ok"]
    all_rejects = plan.rejects + [Reject(**r) for k in sorted(records) for r in records[k]["rejects"]]
    _merge(store, ok, all_rejects)
    if stop is not None:
        flag = "--strict-ticks" if strict_ticks else "--strict"
        raise StrictError(f"{flag}: {stop} (the {len(ok)} episode(s) done are in the store)")
    return _report(store, plan, records, ok, all_rejects)


def _plan(raw_dir: Path, pipeline: Pipeline, store: Store, strict: bool) -> IngestPlan:
    """Discover the episodes and screen every manifest; under `strict` a refused one stops here."""
    found = discover_episodes(raw_dir)
    episodes, screened = screen_episodes(found.dirs, pipeline.inputs)  # every manifest, before any write
    problems = found.problems + screened
    rejects: list[Reject] = [p.reject for p in problems]
    if strict and rejects:
        _merge(store, [], rejects)
        raise StrictError(f"--strict: {rejects[0]}")
    rejects += found.notes  # folders that are not episodes: reported, never an error
    return IngestPlan([ep.root for ep in episodes], {ep.root: ep.episode_id for ep in episodes}, problems, rejects)


def _sync_tasks(plan: IngestPlan, pipeline: Pipeline, store: Store, executor: Executor, qa_plots: bool,
                progress: Progress | None) -> list[SyncTask]:
    """One sync task per episode, with the latency the pre-pass chose (``camera.latency = "auto"``)."""
    auto = pipeline.camera_latency() is None
    latencies, curves = _latency_pass(plan, pipeline, store, executor, progress) if auto else ({}, {})
    config_digest = fingerprint(pipeline.to_dict())
    return [SyncTask(d, pipeline, store.root, latencies.get(str(d), {}) if auto else None, qa_plots,
                     curves.get(str(d)), config_digest) for d in plan.dirs]


def _latency_pass(plan: IngestPlan, pipeline: Pipeline, store: Store, executor: Executor,
                  progress: Progress | None) -> tuple[dict[str, dict[str, LatencyChoice]], dict[str, Any]]:
    """Per raw episode directory: the latency chosen for each camera, and the correlation curves."""
    estimates = []
    tasks = [LatencyTask(d, pipeline, store.root) for d in plan.dirs]
    for est in executor.map_unordered(latency_prepass, tasks, timeout_s=pipeline.inputs.episode_timeout_s,
                                      on_failure=lambda task, why: {}):
        if est:
            estimates.append(est)
        report(progress, "latency", 1)
    estimates.sort(key=lambda e: e["episode_id"])
    chosen = choose_latencies(estimates, pipeline.camera.latency_default_s, pipeline.latency_estimation.max_stderr_s)
    latencies = {est["raw_dir"]: chosen[est["episode_id"]] for est in estimates}
    curves = {est["raw_dir"]: est.get("curves") for est in estimates}
    return latencies, curves


def _sync_all(tasks: list[SyncTask], plan: IngestPlan, executor: Executor, timeout_s: float, strict: bool,
              strict_ticks: bool, progress: Progress | None) -> tuple[dict[str, dict[str, Any]], Reject | None]:
    """Every episode's merge record by key, and the reject a strict run stopped at (None: it ran through)."""
    records: dict[str, dict[str, Any]] = {}

    def on_failure(task: SyncTask, why: str) -> dict[str, Any]:
        return _sync_failed(task, plan.ids[task.episode_dir], why)

    for rec in executor.map_unordered(sync_episode, tasks, timeout_s=timeout_s, on_failure=on_failure):
        records[rec["key"]] = rec
        report(progress, "sync", 1, hours=rec.get("duration_s", 0.0) / 3600.0)
        if rec["rejects"] and (strict_ticks or (strict and rec["status"] != "ok")):
            # episodes still in flight finish (the executor lets them); nothing new starts
            return records, Reject(**rec["rejects"][0])
    return records, None


def _report(store: Store, plan: IngestPlan, records: dict[str, dict[str, Any]], ok: list[dict[str, Any]],
            rejects: list[Reject]) -> IngestReport:
    return IngestReport(
        store=store.root,
        episodes=len(ok),
        rejected_episodes=len(records) - len(ok) + len(plan.problems),
        steps=sum(r["row"]["n_steps"] for r in ok),
        hours=sum(r["duration_s"] for r in ok) / 3600.0,
        resumed=sum(1 for r in records.values() if r.get("resumed")),
        rejects=rejects,
        latency_methods=dict(Counter(rec["row"]["latency_method"] for rec in ok)),
        time_units=dict(Counter(rec["time_unit"] for rec in ok)),
        latencies=[{"episode_id": rec["episode_id"], "camera": cam, **lat}
                   for rec in ok for cam, lat in rec.get("latency", {}).items()],
    )


def _merge(store: Store, ok: list[dict[str, Any]], rejects: list[Reject]) -> None:
    """Consolidated tables. Episodes ingested earlier from other raw dirs stay in the store."""
    rows = {r["row"]["episode_id"]: r for r in ok}
    if store.episodes_path.exists():
        for old in store.episodes().to_pylist():
            eid = old["episode_id"]
            log_path = store.ingest_log_path(eid)
            if eid not in rows and log_path.exists() and store.episode_files(eid).meta.exists():
                prev = json.loads(log_path.read_text())
                if prev.get("status") == "ok":
                    rows[eid] = prev
                    rejects = rejects + [Reject(**r) for r in prev["rejects"]]
    ordered = [rows[k] for k in sorted(rows)]
    episodes = pa.Table.from_pylist([r["row"] for r in ordered], schema=EPISODE_TABLE_SCHEMA)
    runs = pa.Table.from_pylist([run for r in ordered for run in r["runs"]], schema=RUN_TABLE_SCHEMA)
    atomic_write_parquet(store.episodes_path, episodes)
    atomic_write_parquet(store.runs_path, runs)
    store.write_rejects(STAGE, rejects)
