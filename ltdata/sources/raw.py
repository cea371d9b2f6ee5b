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

import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import video
from ..config import InputsConfig
from ..errors import RejectError
from ..ids import check_id
from ..schema import RAW_FORMAT, RAW_VERSION, ROBOT_TIME, Reason, Reject
from ..store import atomic_write_json, new_tmp_dir, replace_dir
from .guards import STAGE, EpisodeFiles, printable
from .manifest import MAX_MANIFEST_BYTES, parse_manifest

MANIFEST = "manifest.json"
MAX_DEPTH = 32  # folders below the raw directory searched for episodes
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
    latency_ms: float | None = None  # this episode's camera latency (manifest), overriding the pipeline's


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


def read_manifest(episode_dir: Path, inputs: InputsConfig | None = None) -> RawEpisode:
    """The validated manifest of one episode with its file paths checked (``guards.EpisodeFiles``).

    Every problem is a RejectError naming the manifest field: ``invalid_id`` for an episode id or
    camera name outside the id rule, ``bad_manifest`` for any other malformed field, and the path
    guards' reasons (``path_outside``, ``not_a_file``, ``too_large``).
    """
    cfg = inputs or InputsConfig()
    episode_dir = Path(episode_dir)
    path = episode_dir / MANIFEST
    if not path.exists() and not path.is_symlink():
        raise RejectError(STAGE, printable(path), "", Reason.MISSING_FILE, "no manifest.json in episode directory")
    files = EpisodeFiles(episode_dir, path, cfg)
    files.file(MANIFEST, "manifest", MAX_MANIFEST_BYTES / (1 << 20))
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_MANIFEST_BYTES + 1)
    except OSError as exc:
        raise RejectError(STAGE, printable(path), "manifest", Reason.BAD_MANIFEST,
                          f"unreadable manifest: {exc.strerror}") from None
    m = parse_manifest(path, data)
    file = files.file
    log = m.robot_log
    robot_log = RobotLogSpec(file(log.path, "robot_log.path", cfg.max_table_mb), log.resolved_format(), log.topic)
    cameras = [
        CameraSpec(
            name=cam.name,
            path=file(cam.path, f"cameras[{i}].path", cfg.max_video_mb),
            frame_times=None if cam.frame_times is None else file(cam.frame_times, f"cameras[{i}].frame_times",
                                                                    cfg.max_table_mb),
            primary=cam.primary or (i == 0 and not any(c.primary for c in m.cameras)),
            start_time=cam.start_time,
            latency_ms=cam.latency_ms,
        )
        for i, cam in enumerate(m.cameras)
    ]
    return RawEpisode(
        root=episode_dir,
        episode_id=m.episode_id,
        robot_id=m.robot_id,
        operator=m.operator,
        prompts=list(m.prompts),
        time_unit=m.time_unit,
        robot_log=robot_log,
        cameras=cameras,
        extra=dict(m.extra),
    )


@dataclass
class Discovery:
    """What `discover_episodes` found: episode folders, rejected folders, and notes on other folders."""

    dirs: list[Path]
    problems: list[RejectError]  # folders that look like episodes but cannot be one (e.g. a non-UTF-8 name)
    notes: list[Reject]  # folders holding no episode (``not_an_episode``): reported, never an error


def discover_episodes(raw_dir: Path) -> Discovery:
    """Episode folders under `raw_dir` (itself, or any folder below holding a manifest.json).

    Symlinked folders are followed once (a folder reached twice, or a link cycle, is visited once);
    hidden folders (writers' temporary ones) are skipped; the topmost folders holding no episode
    are noted. Folders are visited in sorted order, so the result never depends on the file system.
    """
    raw_dir = Path(raw_dir)
    if not raw_dir.is_dir():
        raise FileNotFoundError(raw_dir)
    found = Discovery([], [], [])
    seen: set[str] = set()

    def note(folder: Path, message: str) -> None:
        found.notes.append(Reject(STAGE, printable(folder), "", Reason.NOT_AN_EPISODE.value, message))

    def visit(folder: Path, depth: int) -> bool | None:
        """Whether `folder` holds an episode (None: already visited)."""
        real = os.path.realpath(folder)
        if real in seen:
            return None
        seen.add(real)
        if (folder / MANIFEST).exists() or (folder / MANIFEST).is_symlink():
            try:
                str(folder).encode("utf-8")
            except UnicodeEncodeError:
                found.problems.append(RejectError(STAGE, printable(folder), "", Reason.INVALID_ID,
                                                  "folder name is not valid UTF-8 (rename it)"))
                return True
            found.dirs.append(folder)
            return True
        if depth >= MAX_DEPTH:
            note(folder, f"deeper than {MAX_DEPTH} folders below the raw directory; not searched")
            return False
        try:
            children = sorted((p for p in folder.iterdir() if not p.name.startswith(".") and p.is_dir()),
                              key=lambda p: os.fsencode(p.name))
        except OSError as exc:
            found.problems.append(RejectError(STAGE, printable(folder), "", Reason.UNREADABLE,
                                              f"cannot list folder: {exc.strerror}"))
            return False
        held = {child: visit(child, depth + 1) for child in children}
        if any(held.values()) or depth == 0:
            for child, has in held.items():
                if has is False:
                    note(child, "folder holds no manifest.json (not an episode); skipped")
        return any(held.values())

    visit(raw_dir, 0)
    return found


def screen_episodes(dirs: list[Path], inputs: InputsConfig) -> tuple[list[RawEpisode], list[RejectError]]:
    """Read every manifest before anything is written: the episodes to ingest, and the rejected folders.

    A manifest that fails `read_manifest` is rejected here. Two folders with one episode id: the first
    by path is kept and each later one is a ``duplicate_episode`` reject naming both, so the result
    does not depend on the order workers finish in.
    """
    kept: list[RawEpisode] = []
    problems: list[RejectError] = []
    first: dict[str, Path] = {}
    for folder in sorted(dirs, key=os.fsencode):
        try:
            raw = read_manifest(folder, inputs)
        except RejectError as exc:
            problems.append(exc)
            continue
        if raw.episode_id in first:
            problems.append(RejectError(
                STAGE, str(raw.manifest_path), "episode_id", Reason.DUPLICATE_EPISODE,
                f"episode id {raw.episode_id!r} is also used by {first[raw.episode_id]}, which is kept (the first "
                f"by path); {folder} is not ingested (give it another id)"))
            continue
        first[raw.episode_id] = folder
        kept.append(raw)
    return kept, problems


# ---------------------------------------------------------------------------- writer


class RawCameraWriter:
    """Encodes frames to a video file and records one receive time per frame."""

    def __init__(self, path: Path, fps: float, width: int, height: int, codec: str, bit_rate: int | None,
                 crf: int | None):
        self.path = path
        self._container = video.open_output(path)
        rate = Fraction(fps).limit_denominator(1001)
        options = {}
        if not bit_rate and crf is not None and codec in ("libx264", "h264", "libx265"):
            options["crf"] = str(crf)
        if codec in ("libx264", "h264"):
            options.setdefault("preset", "veryfast")
            options["bf"] = "0"
        self._stream = video.add_video_stream(self._container, codec, rate, width, height, time_base=1 / rate,
                                              options=options, bit_rate=bit_rate)
        self._receive: list[int] = []
        self._hardware: list[int] = []

    def add_frame(self, rgb: np.ndarray, receive_time: int, hardware_time: int | None = None) -> None:
        frame = video.rgb_frame(rgb)
        frame.pts = len(self._receive)
        video.encode(self._container, self._stream, frame)
        self._receive.append(int(receive_time))
        if hardware_time is not None:
            self._hardware.append(int(hardware_time))

    def close(self) -> tuple[list[int], list[int]]:
        video.flush(self._container, self._stream)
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
        self.final_dir = Path(raw_dir) / check_id(episode_id, "episode id")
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
        values = {"effector_x": effector_xy[0], "effector_y": effector_xy[1], "target_x": target_xy[0],
                  "target_y": target_xy[1], **extra}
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
        check_id(name, "camera name")
        writer = RawCameraWriter(self.tmp_dir / f"{name}.mp4", fps, width, height, codec, bit_rate, crf)
        self._cameras[name] = (writer, primary or not self._cameras)
        return writer

    def close(self) -> Path:
        if self._robot_table is not None:
            table = self._robot_table
        else:
            columns = {k: pa.array(v, pa.float64()) for k, v in self._log_columns.items()}
            table = pa.table({ROBOT_TIME: pa.array(self._log_times, pa.int64()), **columns})
        pq.write_table(table, self.tmp_dir / "robot.parquet")
        cameras = []
        for name, (writer, primary) in self._cameras.items():
            receive, hardware = writer.close()
            cols = {RECEIVE_TIME: pa.array(receive, pa.int64())}
            if hardware:
                cols[HARDWARE_TIME] = pa.array(hardware, pa.int64())
            pq.write_table(pa.table(cols), self.tmp_dir / f"{name}.frames.parquet")
            cameras.append({"name": name, "path": f"{name}.mp4", "frame_times": f"{name}.frames.parquet",
                            "primary": primary})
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
