"""Typed pipeline definitions: the defaults of every section and the bundled pipelines.

A pipeline definition (``pipelines/*.toml``) describes one setup (rates, sizes, latency, column
names). Loading is strict (``ltdata.overrides``: unknown keys, wrong types and out-of-range values
are errors, so a typo never silently falls back to a default); the override API is re-exported here.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from . import schema as _schema
from .errors import UsageError
from .overrides import (
    Override,
    apply_overrides,
    describe_overrides,
    gather_overrides,
    load_toml_dataclass,
    parse_dataclass,
    parse_set_option,
)

__all__ = ["AnnotateConfig", "CameraConfig", "ExecutorConfig", "FrameTimesConfig", "InputsConfig", "LabelsConfig",
           "LatencyEstimationConfig", "OutputConfig", "Override", "Pipeline", "PublishConfig", "RldsConfig",
           "RldsImportConfig", "RobotLogConfig", "SyncConfig", "apply_overrides", "bundled_pipeline_dir",
           "bundled_pipelines", "describe_overrides", "gather_overrides", "load_pipeline", "load_toml_dataclass",
           "parse_dataclass", "parse_pipeline", "parse_set_option"]


@dataclass
class RobotLogConfig:
    """The ~100 Hz robot log: its rate, time unit and how its columns map onto ours."""

    rate_hz: float = 100.0
    time_unit: str = "auto"  # s | ms | us | ns | auto (picked from rate_hz)
    # canonical name -> raw column name (or dotted field path inside an MCAP message)
    columns: dict[str, str] = field(default_factory=dict)
    gap_tolerance_s: float = 0.05  # a larger hole between two log rows breaks the episode
    mcap_topic: str = ""  # "" = the only topic in the file
    # rows out of time order are dropped and reported; more than this share of the log rejects the episode
    max_unordered_share: float = 0.01

    def __post_init__(self) -> None:
        _known_columns("robot_log.columns", self.columns, (_schema.ROBOT_TIME, *_schema.ROBOT_REQUIRED))


@dataclass
class FrameTimesConfig:
    """A camera's frame-time table (one row per video frame): its column names and time units."""

    # canonical name (receive_time, hardware_time) -> the table's column name
    columns: dict[str, str] = field(default_factory=dict)
    unit: str = ""  # s | ms | us | ns | auto; "" = camera.time_unit (a manifest's time_unit wins over both)
    hardware_unit: str = ""  # of the hardware_time column; "" = the receive times' unit

    def __post_init__(self) -> None:
        _known_columns("camera.frame_times.columns", self.columns, ("receive_time", "hardware_time"))


@dataclass
class CameraConfig:
    """The cameras: nominal rate and size, receive-time unit, frame-time tables and the latency model."""

    rate_hz: float = 30.0
    width: int = 640
    height: int = 360
    time_unit: str = "auto"
    latency: str = "0.08"  # seconds, or "auto" to estimate from the data
    latency_default_s: float = 0.08  # with "auto": used where no estimate can be trusted
    hardware_clock: bool = True  # use hardware frame times from the sidecar when present
    frame_times: FrameTimesConfig = field(default_factory=FrameTimesConfig)
    # a run of this many frames off the fitted frame clock (by > 0.35 period, one side) is a clock_slip reject
    clock_slip_frames: int = 6


def _known_columns(where: str, columns: dict[str, str], known: tuple[str, ...]) -> None:
    unknown = sorted(set(columns) - set(known))
    if unknown:
        raise UsageError(f"{where}: unknown canonical name(s) {unknown}; map {list(known)} to your column names")


@dataclass
class LatencyEstimationConfig:
    """`--camera-latency auto`: fit image motion energy with the lagged speed and sweep rate of the
    measured effector (docs/sync.md)."""

    min_s: float = 0.0
    max_s: float = 0.5
    max_stderr_s: float = 0.005  # confident only with a standard error at most this
    blocks: int = 8  # stretches of the episode for the jackknife
    stderr_floor_s: float = 0.001  # added (in quadrature) to the jackknife: what every block shares
    min_r2: float = 0.3  # the lagged robot motion must explain this share of the image motion
    position_smooth_s: float = 0.06  # effector positions are box-smoothed before differentiating
    diff_threshold: int = 20  # grey levels; smaller differences are codec noise and shading
    width: int = 160  # motion energy is computed on a grey image about this wide


@dataclass
class SyncConfig:
    """The tick grid and frame choice of the pseudo-synchronous output."""

    control_rate_hz: float = 5.0
    frame_choice: Literal["latest", "nearest"] = "latest"
    frame_tolerance_s: float = 0.0  # 0 = two camera frame periods: one dropped frame is not a gap
    # "grid": ticks at multiples of the control period on the robot clock (a simulator's own control
    # ticks); "robust": the grid shifted by under a frame period so that ticks sit farthest from where
    # the frame choice flips (midway between captures for "latest"), where latency errors and capture
    # jitter below half a frame period cannot change a tick's frame
    tick_phase: Literal["grid", "robust"] = "grid"
    min_run_steps: int = 1


@dataclass
class OutputConfig:
    """Image size the policies see (publish resizes to it)."""

    image_width: int = 320
    image_height: int = 180


@dataclass
class LabelsConfig:
    """`ltdata relabel-join`: how hindsight labels become segments (rules in docs/labels.md)."""

    time_unit: str = ""  # "s" | "frame"; "" = each label file must say (unit column or start_s/start_frame)
    clip_tolerance_s: float = 1.0  # a label may overhang the synced range (or the video) by this much
    min_steps: int = 1  # full control steps a demonstration needs
    gap_policy: Literal["split", "reject"] = "split"  # a label spanning a run gap
    nfkc: bool = False  # text: Unicode NFKC before the paper's punctuation/whitespace rule
    lowercase: bool = False  # text: lowercase before it
    # longest cleaned instruction, in UTF-8 bytes: the Language-Table instruction field (int32[512]); longer is a reject
    max_instruction_bytes: int = _schema.INSTRUCTION_LENGTH


@dataclass
class PublishConfig:
    """`ltdata publish`: layout, split, video encoding and file rollover (LeRobot v3 defaults)."""

    layout: Literal["segments", "collect"] = "segments"
    validation_share: float = 0.05  # of collect episodes (never split by segment: segments overlap)
    codec: Literal["libsvtav1", "h264", "hevc"] = "libsvtav1"
    crf: int = 30
    g: int = 2
    preset: str = ""  # "" = LeRobot's default for the codec (svt-av1: 12)
    pix_fmt: str = "yuv420p"
    image_width: int = 0  # 0 = output.image_width
    image_height: int = 0  # 0 = output.image_height
    interpolation: str = "AREA"  # swscale filter used to resize
    chunks_size: int = 1000
    data_files_size_in_mb: float = 100.0
    video_files_size_in_mb: float = 200.0


@dataclass
class RldsConfig:
    """`ltdata publish --format rlds`: the TFDS dataset's identity and shards (docs/rlds.md)."""

    name: str = "ltdata_language_table"  # TFDS dataset name: OUT/<name>/<version>/
    version: str = "1.0.0"
    variant: Literal["tfrecord", "array_record"] = "tfrecord"  # array_record: readable without TensorFlow
    shard_size_mb: float = 256.0  # a shard closes once it holds at least this much
    jpeg_quality: int = 95  # JPEG quality (1..100) of every image ltdata writes (~12.5 KB per 180x320 frame at 95)


@dataclass
class RldsImportConfig:
    """`ltdata ingest --from rlds`: where an RLDS dataset keeps each store feature ("/" paths in a step).

    Defaults read the public Language-Table datasets. Generic Open-X datasets map their keys here,
    e.g. ``image = "observation/image"``, ``instruction = "language_instruction"``, and pick two
    components of wider vectors with the ``*_dims`` lists.
    """

    image: str = _schema.RLDS_RGB
    camera: str = "rgb"  # the store camera name the images land under
    effector: str = _schema.EFFECTOR.rlds
    effector_target: str = _schema.EFFECTOR_TARGET.rlds  # "" = the dataset has none: use the effector
    action: str = _schema.ACTION.rlds
    instruction: str = _schema.RLDS_INSTRUCTION  # int32 UTF-8 bytes (Language-Table) or a string feature
    episode_id: str = ""  # "" = top-level episode_id, else episode_metadata/episode_id, else <split>-<index>
    effector_dims: list[int] = field(default_factory=lambda: [0, 1])
    action_dims: list[int] = field(default_factory=lambda: [0, 1])
    splits: list[str] = field(default_factory=list)  # empty = every split
    annotator: str = "rlds"  # recorded on the segments the instructions become


@dataclass
class InputsConfig:
    """What ingest accepts from raw episodes it cannot trust (docs/raw-format.md, docs/bad-input.md).

    Paths stay inside their episode folder unless allowed; tables are read whole, so their size is
    bounded; positions must lie in the workspace target box (``ltdata/workspace.py``) plus a margin,
    or in ``position_box_m`` = [x_min, x_max, y_min, y_max] (metres) for another setup.
    """

    allow_outside_paths: bool = False  # manifest paths may leave the episode folder (absolute, ../, symlinks)
    max_table_mb: float = 1024.0  # robot logs and frame-time tables (read into memory)
    max_video_mb: float = 65536.0  # videos (streamed)
    episode_timeout_s: float = 600.0  # per episode and pass; 0 = no limit
    position_margin_m: float = 0.1
    position_box_m: list[float] = field(default_factory=list)  # empty = the workspace target box

    def __post_init__(self) -> None:
        for name in ("max_table_mb", "max_video_mb", "episode_timeout_s", "position_margin_m"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0:
                raise UsageError(f"inputs.{name} = {value!r}: must be a finite number >= 0")
        box = self.position_box_m
        if box and (len(box) != 4 or not all(map(math.isfinite, box)) or box[0] >= box[1] or box[2] >= box[3]):
            raise UsageError(f"inputs.position_box_m = {box!r}: write [x_min, x_max, y_min, y_max] (metres, min < max)")


@dataclass
class AnnotateConfig:
    """`ltdata annotate`: the paper's quota per episode and annotator (12 medium + 12 short horizon
    labels) and the label lengths (video seconds) each horizon takes; longer labels count for neither."""

    short_max_s: float = 4.0  # a label up to this long counts as short horizon
    medium_max_s: float = 30.0  # longer than short_max_s, up to this: medium horizon
    short_quota: int = 12
    medium_quota: int = 12


@dataclass
class ExecutorConfig:
    """Where the per-episode work runs (docs/scale.md): `local` processes or a `ray` cluster. It says
    how, never what: the output is the same bytes either way, so this section is left out of
    `Pipeline.to_dict` (every fingerprint, and the pipeline a store records). The command line's
    --executor, --ray-address and --workers win over it."""

    kind: Literal["local", "ray"] = "local"
    ray_address: str = ""  # "" = a running cluster if there is one, else a Ray instance started here
    workers: int = 0  # 0 = the command's default (1); local: processes; a Ray started here: its CPUs

    def __post_init__(self) -> None:
        if self.workers < 0:
            raise UsageError(f"executor.workers = {self.workers}: must be >= 0 (0: the command's default)")


@dataclass
class Pipeline:
    name: str = "custom"
    robot_type: str = "xarm6"
    robot_log: RobotLogConfig = field(default_factory=RobotLogConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    latency_estimation: LatencyEstimationConfig = field(default_factory=LatencyEstimationConfig)
    sync: SyncConfig = field(default_factory=SyncConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    labels: LabelsConfig = field(default_factory=LabelsConfig)
    publish: PublishConfig = field(default_factory=PublishConfig)
    rlds: RldsConfig = field(default_factory=RldsConfig)
    rlds_import: RldsImportConfig = field(default_factory=RldsImportConfig)
    inputs: InputsConfig = field(default_factory=InputsConfig)
    annotate: AnnotateConfig = field(default_factory=AnnotateConfig)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)

    def to_dict(self) -> dict[str, Any]:
        """What the pipeline makes (fingerprinted, recorded in stores): every section but `executor`."""
        d = dataclasses.asdict(self)
        del d["executor"]
        return d

    @property
    def control_period_ns(self) -> int:
        return round(1e9 / self.sync.control_rate_hz)

    def camera_latency(self) -> float | None:
        """Configured latency in seconds, or None for `auto`."""
        return None if self.camera.latency == "auto" else float(self.camera.latency)


def parse_pipeline(data: dict[str, Any], where: str = "pipeline") -> Pipeline:
    return parse_dataclass(Pipeline, data, where)


def bundled_pipeline_dir() -> Path:
    """`pipelines/` of a source checkout, else the copy installed as package data."""
    checkout = Path(__file__).resolve().parents[1] / "pipelines"
    if checkout.is_dir():
        return checkout
    return Path(str(importlib.resources.files("ltdata_pipelines")))


def bundled_pipelines() -> list[str]:
    return sorted(p.stem for p in bundled_pipeline_dir().glob("*.toml"))


def load_pipeline(name_or_path: str | Path | None) -> Pipeline:
    """A bundled pipeline by name (e.g. ``language_table_real``) or a TOML file path."""
    if name_or_path is None:
        return Pipeline()
    path = Path(name_or_path)
    if not path.suffix and not path.exists():
        path = bundled_pipeline_dir() / f"{name_or_path}.toml"
        if not path.exists():
            raise UsageError(
                f"unknown pipeline {name_or_path!r}; bundled: {', '.join(bundled_pipelines())} "
                "(or give a path to a .toml file)"
            )
    return load_toml_dataclass(Pipeline, path, "pipeline file")


