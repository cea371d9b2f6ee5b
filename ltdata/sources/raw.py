"""The canonical raw collect-episode layout (docs/raw-format.md): manifest, reader and writer.

One directory per episode::

    <episode>/manifest.json          format, episode id, robot, operator, prompts, files, extra
    <episode>/robot.parquet          host time + effector/target xy (+ any numeric columns)
    <episode>/<camera>.mp4           video, any codec PyAV decodes
    <episode>/<camera>.frames.parquet   one host receive time per video frame (optional)

Every producer (the simulated collector, the robot recorder, tests) writes through
`RawEpisodeWriter`, so `ltdata ingest` has no special cases.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import RejectError
from ..schema import RAW_FORMAT, RAW_VERSION, ROBOT_TIME, TIME_UNITS, Reason
from ..store import atomic_write_json, new_tmp_dir, replace_dir

MANIFEST = "manifest.json"
ROBOT_LOG_FORMATS = ("parquet", "csv", "jsonl", "mcap")
RECEIVE_TIME = "receive_time"
HARDWARE_TIME = "hardware_time"


@dataclass(frozen=True)
class RobotLogSpec:
    path: Path
    format: str
    topic: str = ""


@dataclass(frozen=True)
class CameraSpec:
    name: str
    path: Path
    frame_times: Path | None  # sidecar with one receive time per frame
    primary: bool
    start_time: float | None  # receive time of the first frame, when there is no sidecar


@dataclass
class RawEpisode:
    """A raw episode as described by its manifest (paths resolved)."""

    root: Path
    episode_id: str
    robot_id: str
    operator: str
    prompts: list[str]
    time_unit: str | None
    robot_log: RobotLogSpec
    cameras: list[CameraSpec]
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST

    @property
    def primary_camera(self) -> CameraSpec:
        return next(c for c in self.cameras if c.primary)

    def input_files(self) -> list[Path]:
        files = [self.manifest_path, self.robot_log.path]
        for cam in self.cameras:
            files.append(cam.path)
            if cam.frame_times is not None:
                files.append(cam.frame_times)
        return files

    def metadata(self) -> dict[str, Any]:
        return {
            "episode_id": self.episode_id,
            "robot_id": self.robot_id,
            "operator": self.operator,
            "prompts": self.prompts,
            "extra": self.extra,
        }


def _bad(path: Path, message: str) -> RejectError:
    return RejectError("ingest", str(path), "manifest", Reason.BAD_MANIFEST, message)


def read_manifest(episode_dir: Path) -> RawEpisode:
    path = episode_dir / MANIFEST
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise RejectError("ingest", str(path), "", Reason.MISSING_FILE, "no manifest.json in episode directory") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _bad(path, f"unreadable manifest: {exc}") from None
    if not isinstance(data, dict) or data.get("format") != RAW_FORMAT:
        raise _bad(path, f"not an ltdata raw manifest (format must be {RAW_FORMAT!r})")
    if int(data.get("version", 0)) > RAW_VERSION:
        raise _bad(path, f"raw format version {data.get('version')} is newer than this ltdata reads ({RAW_VERSION})")
    for key in ("episode_id", "robot_log", "cameras"):
        if key not in data:
            raise _bad(path, f"missing key {key!r}")
    unit = data.get("time_unit")
    if unit is not None and unit != "auto" and unit not in TIME_UNITS:
        raise _bad(path, f"time_unit {unit!r} is not one of {sorted(TIME_UNITS)} or 'auto'")
    log = data["robot_log"]
    fmt = log.get("format") or Path(log.get("path", "")).suffix.lstrip(".")
    if fmt not in ROBOT_LOG_FORMATS:
        raise _bad(path, f"robot_log format {fmt!r} is not one of {ROBOT_LOG_FORMATS}")
    cams = data["cameras"]
    if not isinstance(cams, list) or not cams:
        raise _bad(path, "cameras must be a non-empty list")
    cameras = []
    for i, cam in enumerate(cams):
        if "name" not in cam or "path" not in cam:
            raise _bad(path, f"cameras[{i}] needs 'name' and 'path'")
        cameras.append(
            CameraSpec(
                name=str(cam["name"]),
                path=episode_dir / cam["path"],
                frame_times=episode_dir / cam["frame_times"] if cam.get("frame_times") else None,
                primary=bool(cam.get("primary", False)),
                start_time=cam.get("start_time"),
            )
        )
    primaries = [c for c in cameras if c.primary]
    if len(primaries) > 1:
        raise _bad(path, "more than one primary camera")
    if not primaries:
        cameras[0] = CameraSpec(**{**cameras[0].__dict__, "primary": True})
    return RawEpisode(
        root=episode_dir,
        episode_id=str(data["episode_id"]),
        robot_id=str(data.get("robot_id", "")),
        operator=str(data.get("operator", "")),
        prompts=list(data.get("prompts", [])),
        time_unit=unit,
        robot_log=RobotLogSpec(episode_dir / log["path"], fmt, str(log.get("topic", ""))),
        cameras=cameras,
        extra=dict(data.get("extra", {})),
    )


def discover_episodes(raw_dir: Path) -> tuple[list[Path], list[RejectError]]:
    """Episode directories under `raw_dir` (itself, or any folder below holding a manifest)."""
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        raise FileNotFoundError(raw_dir)
    if (raw_dir / MANIFEST).exists():
        return [raw_dir], []
    found = sorted({p.parent for p in raw_dir.rglob(MANIFEST)})
    covered = set(found) | {parent for f in found for parent in f.parents}
    problems = []
    for child in sorted(p for p in raw_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if child not in covered:
            problems.append(
                RejectError("ingest", str(child), "", Reason.MISSING_FILE, "directory holds no manifest.json")
            )
    return found, problems


# ---------------------------------------------------------------------------- writer


class RawCameraWriter:
    """Encodes frames to a video file and records one receive time per frame."""

    def __init__(self, path: Path, fps: float, width: int, height: int, codec: str, bit_rate: int | None, crf: int | None):
        import av

        self.path = path
        self._container = av.open(str(path), "w")
        rate = Fraction(fps).limit_denominator(1001)
        self._stream = self._container.add_stream(codec, rate=rate)
        self._stream.width = width
        self._stream.height = height
        self._stream.pix_fmt = "yuv420p"
        self._stream.time_base = 1 / rate
        options = {}
        if bit_rate:
            self._stream.bit_rate = bit_rate
        elif crf is not None and codec in ("libx264", "h264", "libx265"):
            options["crf"] = str(crf)
        if codec in ("libx264", "h264"):
            options.setdefault("preset", "veryfast")
            options["bf"] = "0"
        self._stream.options = options
        self._receive: list[int] = []
        self._hardware: list[int] = []
        self._av = av

    def add_frame(self, rgb: np.ndarray, receive_time: int, hardware_time: int | None = None) -> None:
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = len(self._receive)
        for packet in self._stream.encode(frame):
            self._container.mux(packet)
        self._receive.append(int(receive_time))
        if hardware_time is not None:
            self._hardware.append(int(hardware_time))

    def close(self) -> tuple[list[int], list[int]]:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        return self._receive, self._hardware


class RawEpisodeWriter:
    """Writes one raw episode in the canonical layout; the directory appears atomically on close.

    Times are integers in ``time_unit`` (default ns) on the host clock. Use as a context manager.
    """

    def __init__(
        self,
        raw_dir: str | Path,
        episode_id: str,
        *,
        robot_id: str = "",
        operator: str = "",
        prompts: list[str] | None = None,
        time_unit: str = "ns",
        extra: dict[str, Any] | None = None,
    ):
        self.final_dir = Path(raw_dir) / episode_id
        self.tmp_dir = new_tmp_dir(Path(raw_dir), episode_id)
        self.episode_id = episode_id
        self.meta = {
            "format": RAW_FORMAT,
            "version": RAW_VERSION,
            "episode_id": episode_id,
            "robot_id": robot_id,
            "operator": operator,
            "prompts": list(prompts or []),
            "time_unit": time_unit,
            "extra": dict(extra or {}),
        }
        self._log_columns: dict[str, list[float]] = {}
        self._log_times: list[int] = []
        self._cameras: dict[str, tuple[RawCameraWriter, bool]] = {}
        self._robot_table: pa.Table | None = None

    def __enter__(self) -> RawEpisodeWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    def add_robot_sample(self, time: int, effector_xy, target_xy, **extra: float) -> None:
        values = {"effector_x": effector_xy[0], "effector_y": effector_xy[1], "target_x": target_xy[0], "target_y": target_xy[1], **extra}
        n = len(self._log_times)
        for key, value in values.items():
            col = self._log_columns.setdefault(key, [float("nan")] * n)
            col.append(float(value))
        self._log_times.append(int(time))
        for col in self._log_columns.values():
            if len(col) < n + 1:
                col.append(float("nan"))

    def set_metadata(self, *, prompts: list[str] | None = None, extra: dict[str, Any] | None = None) -> None:
        """Prompts and extra metadata known only once the episode is over (a recorder's prompt log)."""
        if prompts is not None:
            self.meta["prompts"] = list(prompts)
        if extra is not None:
            self.meta["extra"].update(extra)

    def set_robot_log(self, table: pa.Table) -> None:
        """Write a whole robot-log table at once (must hold a `time` column)."""
        self._robot_table = table

    def add_camera(
        self,
        name: str,
        width: int,
        height: int,
        fps: float = 30.0,
        *,
        primary: bool = False,
        codec: str = "libx264",
        bit_rate: int | None = None,
        crf: int | None = 23,
    ) -> RawCameraWriter:
        writer = RawCameraWriter(self.tmp_dir / f"{name}.mp4", fps, width, height, codec, bit_rate, crf)
        self._cameras[name] = (writer, primary or not self._cameras)
        return writer

    def close(self) -> Path:
        if self._robot_table is not None:
            table = self._robot_table
        else:
            table = pa.table({ROBOT_TIME: pa.array(self._log_times, pa.int64()), **{k: pa.array(v, pa.float64()) for k, v in self._log_columns.items()}})
        pq.write_table(table, self.tmp_dir / "robot.parquet")
        cameras = []
        for name, (writer, primary) in self._cameras.items():
            receive, hardware = writer.close()
            cols = {RECEIVE_TIME: pa.array(receive, pa.int64())}
            if hardware:
                cols[HARDWARE_TIME] = pa.array(hardware, pa.int64())
            pq.write_table(pa.table(cols), self.tmp_dir / f"{name}.frames.parquet")
            cameras.append({"name": name, "path": f"{name}.mp4", "frame_times": f"{name}.frames.parquet", "primary": primary})
        self.meta["robot_log"] = {"path": "robot.parquet", "format": "parquet"}
        self.meta["cameras"] = cameras
        atomic_write_json(self.tmp_dir / MANIFEST, self.meta)
        replace_dir(self.tmp_dir, self.final_dir)
        return self.final_dir

    def abort(self) -> None:
        for writer, _ in self._cameras.values():
            try:
                writer.close()
            except Exception:  # noqa: BLE001 - best effort cleanup of a failed episode
                pass
        import shutil

        shutil.rmtree(self.tmp_dir, ignore_errors=True)
