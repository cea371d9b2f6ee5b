"""Ingest's reading of one raw episode, without pixels: manifest, robot log, every camera's frame
times (a frame-time table, else the container PTS from the manifest's start time) and its fitted
frame clock. A run of frames far off the clock is a reject: their capture times are not known.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import CameraConfig, Pipeline
from ..errors import RejectError
from ..schema import Reason, Reject, Stage
from ..sources.bounds import check_robot_log
from ..sources.raw import HARDWARE_TIME, RECEIVE_TIME, CameraSpec, RawEpisode, read_manifest
from ..sources.robot_log import RobotLog, load_robot_log
from ..sources.tables import check_span, check_times, column, read_table, resolve_time_unit, to_ns
from ..sources.video import VideoInfo, probe_video
from ..store import hash_file
from ..sync.clock import SLIP_SHARE, FrameClock, fit_frame_clock

STAGE = Stage.INGEST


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


def input_hashes(raw: RawEpisode) -> list[str]:
    """Content hashes of the episode's input files: part of every fingerprint of it."""
    return [f"{p.name}:{hash_file(p)}" if p.exists() else f"{p.name}:missing" for p in raw.input_files()]
