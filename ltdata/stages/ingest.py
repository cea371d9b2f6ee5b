"""`ltdata ingest`: raw collect episodes -> synced control-rate steps in the store.

Per episode (a pure function of inputs and config, run by the executor): read the manifest and
robot log, demux every video for its PTS (no pixels), fit each camera's frame clock, place frames
at capture = clock - latency, align on the tick grid, and write the episode directory atomically.
With ``camera.latency = "auto"`` a pre-pass decodes each camera once at low resolution to
estimate the latency (cached in the store); per-episode estimates that are not confident fall
back to the median of the confident ones of the same robot and camera, then to the configured
default. A final step merges episode rows, runs and rejects.
"""

from __future__ import annotations

import json
import logging
import shutil
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa

from .. import schema
from ..config import CameraConfig, Pipeline
from ..errors import InputError, RejectError, StrictError
from ..executor import Executor, LocalExecutor
from ..labels.timeline import write_episode_timeline
from ..schema import NS_PER_S, Reason, Reject
from ..ids import safe_child
from ..sources.bounds import check_robot_log
from ..sources.raw import (HARDWARE_TIME, RECEIVE_TIME, CameraSpec, RawEpisode, discover_episodes, read_manifest,
                           screen_episodes)
from ..sources.robot_log import RobotLog, load_robot_log
from ..sources.tables import check_span, check_times, column, read_table, resolve_time_unit, to_ns
from ..sources.video import VideoInfo, probe_video
from ..store import (
    EPISODE_META,
    EPISODES_FILE,
    FRAME_SCHEMA,
    RUNS_FILE,
    FrameSource,
    Store,
    StoreInfo,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_parquet,
    fingerprint,
    hash_file,
    new_tmp_dir,
    remove_leftover_dirs,
    replace_dir,
    with_store_lock,
)
from ..sync.align import Aligned, CameraTiming, StreamTiming, align
from ..sync.clock import SLIP_SHARE, FrameClock, fit_frame_clock
from ..sync.latency import LatencyEstimate, estimate_latency, motion_energy

STAGE = "ingest"
# Per-episode tables are small and read whole: dictionary pages and statistics only cost time.
EPISODE_PARQUET = {"use_dictionary": False, "write_statistics": False}
LOG_DIR = "ingest_log"  # one result file per raw episode directory (resume + merge)
LATENCY_DIR = "latency"  # cached per-episode latency estimates
log = logging.getLogger("ltdata.ingest")


# ---------------------------------------------------------------------------- reading one episode


@dataclass
class CameraInput:
    spec: CameraSpec
    video: VideoInfo
    receive_ns: np.ndarray
    hardware_ns: np.ndarray | None
    clock: FrameClock
    unit: str


@dataclass
class EpisodeInput:
    raw: RawEpisode
    robot: RobotLog
    cameras: list[CameraInput]
    rejects: list[Reject] = field(default_factory=list)


def _frame_times(cam: CameraSpec, video: VideoInfo, manifest_unit: str | None,
                 cfg: CameraConfig) -> tuple[np.ndarray, np.ndarray | None, str]:
    """Receive (and hardware) times of every frame: from the frame-time table (column names and units
    as `camera.frame_times` says), else the container PTS from the manifest's start_time."""
    if cam.frame_times is None:
        if cam.start_time is None:
            raise RejectError(STAGE, str(cam.path), "", Reason.BAD_MANIFEST,
                              "camera has neither a frame_times sidecar nor a start_time for its PTS")
        unit = manifest_unit or cfg.time_unit
        unit = "s" if unit == "auto" else unit
        start = to_ns(np.asarray([cam.start_time]), unit, cam.path, "start_time")[0]
        pts = video.pts_ns()
        receive = start + (pts - pts[0])
        check_span(receive, cfg.rate_hz, cam.path, "frame PTS")
        return receive, None, unit
    names = {c: cfg.frame_times.columns.get(c, c) for c in (RECEIVE_TIME, HARDWARE_TIME)}
    fmt = cam.frame_times.suffix.lstrip(".")
    fmt = {"txt": "csv", "json": "jsonl", "ndjson": "jsonl"}.get(fmt, fmt)
    table = read_table(cam.frame_times, fmt)
    if names[RECEIVE_TIME] not in table.column_names:
        raise RejectError(STAGE, str(cam.frame_times), "", Reason.MISSING_COLUMN,
                          f"no receive-time column {names[RECEIVE_TIME]!r} (has {table.column_names}); "
                          "name it with camera.frame_times.columns.receive_time")
    raw = column(table, names[RECEIVE_TIME], cam.frame_times)
    if not np.all(np.isfinite(raw.astype(np.float64))):
        i = int(np.flatnonzero(~np.isfinite(raw.astype(np.float64)))[0])
        raise RejectError(STAGE, str(cam.frame_times), f"frame {i}", Reason.NON_FINITE, "receive time is NaN/inf")
    if raw.size != video.n_frames:
        raise RejectError(
            STAGE, str(cam.frame_times), "", Reason.FRAME_COUNT_MISMATCH,
            f"sidecar lists {raw.size} frame times but {cam.path.name} has {video.n_frames} frames",
        )
    unit = resolve_time_unit(raw, manifest_unit or cfg.frame_times.unit or cfg.time_unit, cfg.rate_hz, cam.frame_times,
                             names[RECEIVE_TIME])
    receive = to_ns(raw, unit, cam.frame_times, names[RECEIVE_TIME])
    check_times(receive, cam.frame_times, "frame times")
    check_span(receive, cfg.rate_hz, cam.frame_times, "frame times")
    hardware = None
    if names[HARDWARE_TIME] in table.column_names:
        hw_raw = column(table, names[HARDWARE_TIME], cam.frame_times)
        hw_unit = resolve_time_unit(hw_raw, cfg.frame_times.hardware_unit or unit, cfg.rate_hz, cam.frame_times,
                                    names[HARDWARE_TIME])
        hardware = to_ns(hw_raw, hw_unit, cam.frame_times, names[HARDWARE_TIME])
        check_times(hardware, cam.frame_times, "hardware times")
    return receive, hardware, unit


def _check_clock(cam: CameraSpec, clock: FrameClock, cfg: CameraConfig) -> None:
    """A run of frames far off the fitted frame clock, one side: numbered a slot off, or received in a
    burst the clock cannot place. Either way their capture times are not known: reject, never guess."""
    if clock.slip_run >= cfg.clock_slip_frames:
        period_ms = clock.period_ns / 1e6
        raise RejectError(
            STAGE, str(cam.frame_times or cam.path), f"frames {clock.slip_at}-{clock.slip_at + clock.slip_run - 1}",
            Reason.CLOCK_SLIP,
            f"{clock.slip_run} consecutive frames sit more than {SLIP_SHARE:.0%} of a frame period "
            f"({SLIP_SHARE * period_ms:.1f} ms) "
            f"off the fitted frame clock on one side (residual std {clock.residual_std_ns / 1e6:.1f} ms): their frame "
            f"numbers cannot be trusted (camera.clock_slip_frames = {cfg.clock_slip_frames})",
        )


def read_episode(episode_dir: Path, pipeline: Pipeline, raw: RawEpisode | None = None) -> EpisodeInput:
    """Everything ingest reads of one raw episode (no pixels); `raw`: its manifest, if already read."""
    raw = raw or read_manifest(episode_dir, pipeline.inputs)
    robot = check_robot_log(load_robot_log(raw.robot_log, pipeline.robot_log, raw.time_unit), pipeline.inputs)
    cameras = []
    for spec in raw.cameras:
        video = probe_video(spec.path)
        receive, hardware, unit = _frame_times(spec, video, raw.time_unit, pipeline.camera)
        use_hw = hardware if pipeline.camera.hardware_clock else None
        clock = fit_frame_clock(receive, pipeline.camera.rate_hz, use_hw)
        _check_clock(spec, clock, pipeline.camera)
        cameras.append(CameraInput(spec, video, receive, hardware, clock, unit))
    return EpisodeInput(raw, robot, cameras, list(robot.rejects))


# ---------------------------------------------------------------------------- latency pre-pass


def _estimate_camera(ep: EpisodeInput, cam: CameraInput, pipeline: Pipeline) -> LatencyEstimate:
    motion = motion_energy(cam.spec.path, cam.video.pts, cam.clock.clock_ns, cam.clock.slots, pipeline.latency_estimation)
    return estimate_latency(motion, ep.robot.time_ns, ep.robot.effector, cam.clock.period_ns / 1e9, pipeline.latency_estimation)


def _input_hashes(raw: RawEpisode) -> list[str]:
    return [f"{p.name}:{hash_file(p)}" if p.exists() else f"{p.name}:missing" for p in raw.input_files()]


@dataclass(frozen=True)
class LatencyTask:
    episode_dir: Path
    pipeline: Pipeline
    store_root: Path


def latency_prepass(task: LatencyTask) -> dict[str, Any]:
    """Estimate (or reuse the cached estimate of) each camera's latency for one raw episode."""
    try:
        raw = read_manifest(task.episode_dir, task.pipeline.inputs)
    except RejectError:
        return {}
    pipe = task.pipeline.to_dict()
    fp = fingerprint({k: pipe[k] for k in ("latency_estimation", "camera", "robot_log")}, _input_hashes(raw))
    cache = safe_child(task.store_root / LATENCY_DIR, f"{raw.episode_id}.json")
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
    result = {"episode_id": raw.episode_id, "robot_id": raw.robot_id, "fingerprint": fp, "cameras": cams, "curves": curves}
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


def steps_table(episode_id: str, aligned: Aligned) -> pa.Table:
    n = aligned.n_steps

    def vec(a: np.ndarray) -> pa.Array:
        return pa.FixedSizeListArray.from_arrays(pa.array(a.astype(np.float64).ravel()), 2)

    cols: dict[str, pa.Array] = {
        "episode_id": pa.array([episode_id] * n, pa.string()),
        "run": pa.array(aligned.run, pa.int32()),
        "step": pa.array(aligned.step, pa.int32()),
        "tick": pa.array(aligned.tick, pa.int64()),
        "time_ns": pa.array(aligned.time_ns, pa.int64()),
        schema.EFFECTOR.store: vec(aligned.effector),
        schema.EFFECTOR_TARGET.store: vec(aligned.target),
        schema.ACTION.store: vec(aligned.action),
    }
    for name, values in aligned.extra.items():
        cols[f"extra.{name}"] = pa.array(values, pa.float64())
    for cam in aligned.frame_index:
        cols[schema.frame_index_col(cam)] = pa.array(aligned.frame_index[cam], pa.int64())
        cols[schema.capture_col(cam)] = pa.array(aligned.capture_ns[cam], pa.int64())
        cols[schema.offset_col(cam)] = pa.array(aligned.offset_ns[cam], pa.int64())
    return pa.table(cols)


def _frame_table(cam: CameraInput, latency_ns: int) -> pa.Table:
    n = cam.video.n_frames
    return pa.Table.from_arrays(
        [
            pa.array(np.arange(n, dtype=np.int64)),
            pa.array(cam.video.pts),
            pa.array(cam.video.video_time_s()),
            pa.array(cam.clock.slots),
            pa.array(cam.receive_ns),
            pa.array(cam.clock.clock_ns),
            pa.array(cam.clock.clock_ns - latency_ns),
            pa.nulls(n, pa.int64()),
        ],
        schema=FRAME_SCHEMA,
    )


def _result_path(store_root: Path, key: str) -> Path:
    return safe_child(store_root / LOG_DIR, f"{key}.json")


def sync_episode(task: SyncTask) -> dict[str, Any]:
    """Ingest one raw episode; returns its merge record (also saved for resumes)."""
    key = task.episode_dir.name
    try:
        raw = read_manifest(task.episode_dir, task.pipeline.inputs)
        key = raw.episode_id
        lat_cfg = {c: v.to_dict() for c, v in (task.latencies or {}).items()}
        fp = fingerprint({"pipeline": task.config_digest, "latency": lat_cfg, "qa": task.qa_plots}, _input_hashes(raw))
    except RejectError as exc:
        return {"key": key, "status": "rejected", "rejects": [exc.reject.to_dict()], "fingerprint": None, "resumed": False}

    result_path = _result_path(task.store_root, key)
    if result_path.exists():
        prev = json.loads(result_path.read_text())
        ep_ok = prev.get("status") != "ok" or (Store(task.store_root).episode_dir(key) / EPISODE_META).exists()
        if prev.get("fingerprint") == fp and prev.get("raw_dir") == str(task.episode_dir) and ep_ok:
            return {**prev, "resumed": True}

    try:
        record = _sync(task, raw, fp)
    except RejectError as exc:
        record = {"key": key, "episode_id": raw.episode_id, "raw_dir": str(task.episode_dir), "status": "rejected",
                  "rejects": [exc.reject.to_dict()], "fingerprint": fp}
        Store(task.store_root).discard_episode(key)  # a version ingested earlier is stale now
    atomic_write_bytes(result_path, json.dumps(record, separators=(",", ":")).encode())
    return {**record, "resumed": False}


def _sync_failed(task: SyncTask, episode_id: str, why: str) -> dict[str, Any]:
    """A sync task stopped at its time limit, or whose worker died: a `timeout` reject, nothing of it kept."""
    Store(task.store_root).discard_episode(episode_id, leftovers=True)
    _result_path(task.store_root, episode_id).unlink(missing_ok=True)  # a re-run tries it again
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


def _sync(task: SyncTask, raw: RawEpisode, fp: str) -> dict[str, Any]:
    pipeline = task.pipeline
    ep = read_episode(task.episode_dir, pipeline, raw)
    rejects = list(ep.rejects)
    cam_period = 1e9 / pipeline.camera.rate_hz
    # 0: two frame periods, so that one dropped frame before a tick is not a gap
    tol_s = pipeline.sync.frame_tolerance_s
    tol = int(tol_s * NS_PER_S) if tol_s > 0 else int(round(2 * cam_period))
    latencies = {cam.spec.name: _latency_for(cam.spec, task) for cam in ep.cameras}
    timings = []
    for cam in ep.cameras:
        lat_ns = int(round(latencies[cam.spec.name].latency_s * NS_PER_S))
        timings.append(CameraTiming(cam.spec.name, cam.clock.clock_ns - lat_ns))
    robot = ep.robot
    lo = max([int(robot.time_ns[0])] + [int(t.capture_ns[0]) for t in timings])
    hi = min([int(robot.time_ns[-1])] + [int(t.capture_ns[-1]) for t in timings])
    if hi < lo:
        raise RejectError(STAGE, str(raw.manifest_path), "", Reason.NO_OVERLAP,
                          _no_overlap(robot.time_ns, timings))
    streams = StreamTiming(robot.time_ns, robot.effector, robot.target, robot.extra, timings)
    aligned = align(
        streams,
        pipeline.control_period_ns,
        frame_choice=pipeline.sync.frame_choice,
        frame_tolerance_ns=tol,
        robot_gap_ns=int(pipeline.robot_log.gap_tolerance_s * NS_PER_S),
        min_run_steps=pipeline.sync.min_run_steps,
    )
    if aligned.n_steps == 0:
        raise RejectError(STAGE, str(raw.manifest_path), "", Reason.TOO_SHORT,
                          f"no complete {pipeline.sync.control_rate_hz:g} Hz step in the {(hi - lo) / 1e9:.3f} s the streams share")
    for d in aligned.dropped:
        at = (d.time_ns - int(robot.time_ns[0])) / NS_PER_S  # seconds from the episode start, not epoch ns
        rejects.append(Reject(STAGE, str(raw.manifest_path), f"tick {d.tick} (t={at:.3f} s)", d.reason.value, d.detail))
    for cam, choice in latencies.items():
        if choice.method == "fallback":
            rejects.append(Reject(STAGE, str(raw.manifest_path), f"camera {cam}", Reason.LATENCY_FALLBACK.value,
                                  f"used the default latency {choice.latency_s * 1e3:.0f} ms: {choice.why}"))

    store_root = task.store_root
    final_dir = Store(store_root).episode_dir(raw.episode_id)
    tmp = new_tmp_dir(final_dir.parent, raw.episode_id)
    try:
        atomic_write_parquet(tmp / "steps.parquet", steps_table(raw.episode_id, aligned), **EPISODE_PARQUET)
        for cam in ep.cameras:
            lat_ns = int(round(latencies[cam.spec.name].latency_s * NS_PER_S))
            frames = _frame_table(cam, lat_ns)
            atomic_write_parquet(tmp / f"frames.{cam.spec.name}.parquet", frames, **EPISODE_PARQUET)
            if cam.spec.name == raw.primary_camera.name:  # relabel-join's timeline index, built here in the workers
                write_episode_timeline(tmp, raw.episode_id, frames, fp)
        runs = run_rows(raw.episode_id, aligned)
        meta = {
            "episode_id": raw.episode_id,
            "raw_dir": str(task.episode_dir),
            "fingerprint": fp,
            "control_rate_hz": pipeline.sync.control_rate_hz,
            "metadata": raw.metadata(),
            "primary_camera": raw.primary_camera.name,
            "robot_log": {"path": str(robot.path), "rows": int(robot.time_ns.size), "time_unit": robot.unit,
                          "extra_columns": sorted(robot.extra)},
            "cameras": {
                cam.spec.name: {
                    "source": FrameSource("video", str(cam.spec.path.resolve()), cam.video.stream_index, cam.video.time_base,
                                          width=cam.video.width, height=cam.video.height).to_dict(),
                    "codec": cam.video.codec,
                    "n_frames": cam.video.n_frames,
                    "time_unit": cam.unit,
                    "clock": cam.clock.summary(),
                    "latency": latencies[cam.spec.name].to_dict(),
                    "frame_tolerance_ns": tol,
                }
                for cam in ep.cameras
            },
            "counts": {"grid_ticks": aligned.grid_ticks, "steps": aligned.n_steps, "runs": aligned.n_runs,
                       "dropped_steps": len(aligned.dropped)},
            "runs": runs,
        }
        atomic_write_json(tmp / EPISODE_META, meta, indent=None)
        if task.qa_plots:
            from ..sync.qa import sync_qa_png

            sync_qa_png(tmp / "sync_qa.png", raw.episode_id, aligned, latencies, task.curves, cam_period / 1e6)
        replace_dir(tmp, final_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    duration_s = (int(robot.time_ns[-1]) - int(robot.time_ns[0])) / 1e9
    primary = raw.primary_camera.name
    row = {
        "episode_id": raw.episode_id,
        "robot_id": raw.robot_id,
        "operator": raw.operator,
        "raw_dir": str(task.episode_dir),
        "primary_camera": primary,
        "cameras": [c.spec.name for c in ep.cameras],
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
            "fingerprint": fp, "row": row, "runs": runs, "rejects": [r.to_dict() for r in rejects], "duration_s": duration_s,
            "time_unit": robot.unit, "latency": {cam: choice.to_dict() for cam, choice in latencies.items()}}


def run_rows(episode_id: str, aligned: Aligned) -> list[dict[str, Any]]:
    rows = []
    for r in range(aligned.n_runs):
        sel = np.flatnonzero(aligned.run == r)
        rows.append({"episode_id": episode_id, "run": r, "n_steps": int(sel.size), "first_tick": int(aligned.tick[sel[0]]),
                     "start_ns": int(aligned.time_ns[sel[0]]), "end_ns": int(aligned.time_ns[sel[-1]])})
    return rows


def _no_overlap(robot_ns: np.ndarray, timings: list[CameraTiming]) -> str:
    """Where the streams lie, in seconds from the robot log's first row (epoch nanoseconds read badly)."""
    t0 = int(robot_ns[0])

    def s(t: Any) -> str:
        return f"{(int(t) - t0) / NS_PER_S:.3f}"

    cams = ", ".join(f"{t.name} {s(t.capture_ns[0])}..{s(t.capture_ns[-1])} s" for t in timings)
    return f"robot log 0..{s(robot_ns[-1])} s and camera capture times ({cams}) do not overlap"


# ---------------------------------------------------------------------------- the stage


EPISODE_TABLE_SCHEMA = pa.schema([
    ("episode_id", pa.string()), ("robot_id", pa.string()), ("operator", pa.string()), ("raw_dir", pa.string()),
    ("primary_camera", pa.string()), ("cameras", pa.list_(pa.string())), ("n_steps", pa.int64()), ("n_runs", pa.int64()),
    ("start_ns", pa.int64()), ("end_ns", pa.int64()), ("duration_s", pa.float64()), ("latency_s", pa.float64()),
    ("latency_method", pa.string()), ("fingerprint", pa.string()), ("metadata", pa.string()),
])
RUN_TABLE_SCHEMA = pa.schema([
    ("episode_id", pa.string()), ("run", pa.int64()), ("n_steps", pa.int64()), ("first_tick", pa.int64()),
    ("start_ns", pa.int64()), ("end_ns", pa.int64()),
])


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
                "steps": self.steps, "hours": round(self.hours, 4), "resumed": self.resumed, "rejects": len(self.rejects),
                "latency_methods": self.latency_methods, "time_units": self.time_units,
                "latency_fallbacks": sum(1 for lat in self.latencies if lat["method"] == "fallback")}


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
    progress: Callable[[str, int, float], None] | None = None,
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
    store = Store.create(out, StoreInfo(control_rate_hz=pipeline.sync.control_rate_hz, pipeline=pipeline.to_dict()))
    remove_leftover_dirs(store.root / "episodes")  # of a crashed run (one writer per store at a time)
    found = discover_episodes(raw_dir)
    episodes, screened = screen_episodes(found.dirs, pipeline.inputs)  # every manifest, before any write
    dirs = [ep.root for ep in episodes]
    ids = {ep.root: ep.episode_id for ep in episodes}
    problems = found.problems + screened
    rejects: list[Reject] = [p.reject for p in problems]
    if (strict or strict_ticks) and rejects:
        _merge(store, [], rejects)
        raise StrictError(f"--strict: {rejects[0]}")
    rejects += found.notes  # folders that are not episodes: reported, never an error
    timeout_s = pipeline.inputs.episode_timeout_s

    auto = pipeline.camera_latency() is None
    latencies: dict[str, dict[str, LatencyChoice]] = {}  # by raw episode directory
    curves: dict[str, Any] = {}
    if auto:
        estimates = []
        for est in executor.map_unordered(latency_prepass, [LatencyTask(d, pipeline, store.root) for d in dirs],
                                          timeout_s=timeout_s, on_failure=lambda task, why: {}):
            if est:
                estimates.append(est)
            if progress:
                progress("latency", 1, 0.0)
        estimates.sort(key=lambda e: e["episode_id"])
        chosen = choose_latencies(estimates, pipeline.camera.latency_default_s,
                                  pipeline.latency_estimation.max_stderr_s)
        for est in estimates:
            latencies[est["raw_dir"]] = chosen[est["episode_id"]]
            curves[est["raw_dir"]] = est.get("curves")
    config_digest = fingerprint(pipeline.to_dict())
    tasks = [SyncTask(d, pipeline, store.root, latencies.get(str(d), {}) if auto else None, qa_plots, curves.get(str(d)),
                      config_digest) for d in dirs]

    records: dict[str, dict[str, Any]] = {}
    def on_failure(task: SyncTask, why: str) -> dict[str, Any]:
        return _sync_failed(task, ids[task.episode_dir], why)

    stop: Reject | None = None
    for rec in executor.map_unordered(sync_episode, tasks, timeout_s=timeout_s, on_failure=on_failure):
        records[rec["key"]] = rec
        if progress:
            progress("sync", 1, rec.get("duration_s", 0.0) / 3600.0)
        if rec["rejects"] and (strict_ticks or (strict and rec["status"] != "ok")):
            stop = Reject(**rec["rejects"][0])
            break  # episodes still in flight finish (the executor lets them); nothing new starts

    ok = [records[k] for k in sorted(records) if records[k]["status"] == "ok"]
    all_rejects = rejects + [Reject(**r) for k in sorted(records) for r in records[k]["rejects"]]
    _merge(store, ok, all_rejects)
    if stop is not None:
        flag = "--strict-ticks" if strict_ticks else "--strict"
        raise StrictError(f"{flag}: {stop} (the {len(ok)} episode(s) done are in the store)")
    return IngestReport(
        store=store.root,
        episodes=len(ok),
        rejected_episodes=len(records) - len(ok) + len(problems),
        steps=sum(r["row"]["n_steps"] for r in ok),
        hours=sum(r["duration_s"] for r in ok) / 3600.0,
        resumed=sum(1 for r in records.values() if r.get("resumed")),
        rejects=all_rejects,
        latency_methods=dict(Counter(rec["row"]["latency_method"] for rec in ok)),
        time_units=dict(Counter(rec["time_unit"] for rec in ok)),
        latencies=[{"episode_id": rec["episode_id"], "camera": cam, **lat}
                   for rec in ok for cam, lat in rec.get("latency", {}).items()],
    )


def _merge(store: Store, ok: list[dict[str, Any]], rejects: list[Reject]) -> None:
    """Consolidated tables. Episodes ingested earlier from other raw dirs stay in the store."""
    rows = {r["row"]["episode_id"]: r for r in ok}
    old_path = store.root / EPISODES_FILE
    if old_path.exists():
        import pyarrow.parquet as pq

        for old in pq.read_table(old_path).to_pylist():
            eid = old["episode_id"]
            log_path = _result_path(store.root, eid)
            if eid not in rows and log_path.exists() and (store.episode_dir(eid) / EPISODE_META).exists():
                prev = json.loads(log_path.read_text())
                if prev.get("status") == "ok":
                    rows[eid] = prev
                    rejects = rejects + [Reject(**r) for r in prev["rejects"]]
    ordered = [rows[k] for k in sorted(rows)]
    atomic_write_parquet(store.root / EPISODES_FILE, pa.Table.from_pylist([r["row"] for r in ordered], schema=EPISODE_TABLE_SCHEMA))
    atomic_write_parquet(store.root / RUNS_FILE, pa.Table.from_pylist([run for r in ordered for run in r["runs"]], schema=RUN_TABLE_SCHEMA))
    store.write_rejects(STAGE, rejects)
