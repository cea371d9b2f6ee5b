"""Typed pipeline definitions: the defaults, strict TOML loading and dotted CLI overrides.

A pipeline definition (``pipelines/*.toml``) describes one setup (rates, sizes, latency, column
names). Unknown keys are errors so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from . import schema as _schema
from .errors import UsageError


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

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @property
    def control_period_ns(self) -> int:
        return round(1e9 / self.sync.control_rate_hz)

    def camera_latency(self) -> float | None:
        """Configured latency in seconds, or None for `auto`."""
        return None if self.camera.latency == "auto" else float(self.camera.latency)


def _check_type(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise UsageError(f"{where}: expected a table, got {value!r}")
        return _from_dict(tp, value, where)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise UsageError(f"{where}: {value!r} is not one of {list(typing.get_args(tp))}")
        return value
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            try:
                return _check_type(value, arg, where)
            except UsageError:
                continue
        raise UsageError(f"{where}: {value!r} does not match {tp}")
    if origin is dict:
        if not isinstance(value, dict):
            raise UsageError(f"{where}: expected a table, got {value!r}")
        kt, vt = typing.get_args(tp)
        return {_check_type(k, kt, where): _check_type(v, vt, f"{where}.{k}") for k, v in value.items()}
    if origin is list:
        if not isinstance(value, list):
            raise UsageError(f"{where}: expected a list, got {value!r}")
        (it,) = typing.get_args(tp)
        return [_check_type(v, it, f"{where}[{i}]") for i, v in enumerate(value)]
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise UsageError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise UsageError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if isinstance(value, bool):
            raise UsageError(f"{where}: expected a string, got {value!r}")
        return str(value) if isinstance(value, (int, float)) else _expect(value, str, where)
    if tp is bool:
        return _expect(value, bool, where)
    if tp is type(None):
        return _expect(value, type(None), where)
    raise UsageError(f"{where}: unsupported type {tp}")


def _expect(value: Any, tp: type, where: str) -> Any:
    if not isinstance(value, tp):
        raise UsageError(f"{where}: expected {tp.__name__}, got {value!r}")
    return value


def _from_dict(cls: type, data: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise UsageError(f"{where}: unknown key(s) {unknown}; known keys: {sorted(names)}")
    kwargs = {k: _check_value(cls, k, _check_type(v, hints[k], f"{where}.{k}"), f"{where}.{k}")
              for k, v in data.items()}
    return cls(**kwargs)


@dataclass(frozen=True)
class Range:
    """Allowed numbers of one config value; `open_low` excludes `low` itself (rates, sizes: > 0)."""

    low: float | None = None
    high: float | None = None
    open_low: bool = False

    def __call__(self, value: Any) -> str | None:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return None
        too_low = self.low is not None and (value <= self.low if self.open_low else value < self.low)
        if too_low or (self.high is not None and value > self.high):
            return f"{value!r} is out of range: must be {self}"
        return None

    def __str__(self) -> str:
        low = "" if self.low is None else f"{'>' if self.open_low else '>='} {self.low:g}"
        high = "" if self.high is None else f"<= {self.high:g}"
        return " and ".join(p for p in (low, high) if p)


def _latency_text(value: Any) -> str | None:
    """camera.latency: seconds (a number as text) or "auto"."""
    if value == "auto":
        return None
    try:
        seconds = float(value)
    except ValueError:
        return f"{value!r}: write the latency in seconds (e.g. 0.08) or auto"
    return None if seconds >= 0 else f"{value!r}: a latency cannot be negative"


def _time_unit_text(value: Any, allow_empty: bool = False) -> str | None:
    units = [*_schema.TIME_UNITS, "auto"]
    if value in units or (allow_empty and value == ""):
        return None
    return f"{value!r} is not a time unit: one of {units}" + (' or "" (inherit)' if allow_empty else "")


POSITIVE, NON_NEGATIVE, AT_LEAST_ONE, SHARE = Range(0, open_low=True), Range(0), Range(1), Range(0, 1)
# "Class.field" -> check, applied wherever a config value is read (TOML files, --set, flags, checkpoints).
# Values of the other config dataclasses are unconstrained beyond their types.
VALUE_CHECKS: dict[str, Any] = {
    **{f"RobotLogConfig.{k}": POSITIVE for k in ("rate_hz", "gap_tolerance_s")},
    **{f"CameraConfig.{k}": POSITIVE for k in ("rate_hz", "width", "height")},
    "CameraConfig.latency": _latency_text, "CameraConfig.latency_default_s": NON_NEGATIVE,
    "CameraConfig.clock_slip_frames": AT_LEAST_ONE, "RobotLogConfig.max_unordered_share": SHARE,
    "CameraConfig.time_unit": _time_unit_text, "RobotLogConfig.time_unit": _time_unit_text,
    **{f"FrameTimesConfig.{k}": lambda v: _time_unit_text(v, allow_empty=True) for k in ("unit", "hardware_unit")},
    **{f"LatencyEstimationConfig.{k}": POSITIVE for k in ("max_s", "max_stderr_s", "width")},
    "LatencyEstimationConfig.min_s": NON_NEGATIVE, "LatencyEstimationConfig.position_smooth_s": NON_NEGATIVE,
    "LatencyEstimationConfig.stderr_floor_s": NON_NEGATIVE,
    "LatencyEstimationConfig.min_r2": SHARE, "LatencyEstimationConfig.blocks": Range(3),
    "LatencyEstimationConfig.diff_threshold": Range(0, 255),
    "SyncConfig.control_rate_hz": POSITIVE, "SyncConfig.frame_tolerance_s": NON_NEGATIVE,
    "SyncConfig.min_run_steps": AT_LEAST_ONE,
    **{f"OutputConfig.{k}": POSITIVE for k in ("image_width", "image_height")},
    "LabelsConfig.clip_tolerance_s": NON_NEGATIVE, "LabelsConfig.min_steps": AT_LEAST_ONE,
    "LabelsConfig.max_instruction_bytes": AT_LEAST_ONE,
    "PublishConfig.validation_share": SHARE, "PublishConfig.crf": Range(0, 63), "PublishConfig.g": AT_LEAST_ONE,
    **{f"PublishConfig.{k}": NON_NEGATIVE for k in ("image_width", "image_height")},
    **{f"PublishConfig.{k}": POSITIVE for k in ("chunks_size", "data_files_size_in_mb", "video_files_size_in_mb")},
    "RldsConfig.shard_size_mb": POSITIVE, "RldsConfig.jpeg_quality": Range(1, 100),
    **{f"InputsConfig.{k}": POSITIVE for k in ("max_table_mb", "max_video_mb")},
    "InputsConfig.episode_timeout_s": NON_NEGATIVE, "InputsConfig.position_margin_m": NON_NEGATIVE,
    **{f"AnnotateConfig.{k}": POSITIVE for k in ("short_max_s", "medium_max_s")},
    **{f"AnnotateConfig.{k}": NON_NEGATIVE for k in ("short_quota", "medium_quota")},
    # training (ltdata/policy): TrainConfig and its sections
    "TrainConfig.steps": NON_NEGATIVE, "TrainConfig.lr": POSITIVE,
    **{f"TrainConfig.{k}": AT_LEAST_ONE for k in ("batch_size", "grad_accum", "checkpoint_every", "log_every")},
    **{f"TrainConfig.{k}": NON_NEGATIVE for k in ("val_every", "val_batches")},
    **{f"LavaConfig.{k}": AT_LEAST_ONE for k in ("image_height", "image_width", "history", "d_model", "heads",
                                                  "ffn_dim", "head_width", "head_bottleneck", "action_dim")},
    "LavaConfig.dropout": Range(0, 0.99),
    "LoaderConfig.num_workers": NON_NEGATIVE, "LoaderConfig.shuffle_buffer": AT_LEAST_ONE,
    "LoaderConfig.crop_fraction": Range(0, 1, open_low=True), "LoaderConfig.val_fraction": Range(0, 0.99),
    **{f"LoaderConfig.{k}": NON_NEGATIVE for k in ("brightness", "contrast", "saturation")},
    "LoaderConfig.hue": Range(0, 0.5),
    "SimEvalSettings.every": NON_NEGATIVE,
    **{f"SimEvalSettings.{k}": AT_LEAST_ONE for k in ("episodes", "max_steps", "workers")},
    "TextEncoderSpec.learned_dim": AT_LEAST_ONE,
}


def _check_value(cls: type, name: str, value: Any, where: str) -> Any:
    check = VALUE_CHECKS.get(f"{cls.__name__}.{name}")
    problem = check(value) if check else None
    if problem:
        raise UsageError(f"{where}: {problem}")
    return value


def parse_pipeline(data: dict[str, Any], where: str = "pipeline") -> Pipeline:
    return _from_dict(Pipeline, data, where)


def parse_dataclass(cls: type, data: dict[str, Any], where: str) -> Any:
    """Strict, typed construction of any config dataclass (train and policy configs use it too)."""
    return _from_dict(cls, data, where)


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


def load_toml_dataclass(cls: type, path: str | Path, what: str) -> Any:
    """A config dataclass from a TOML file, strictly (pipelines, training configs)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (FileNotFoundError, IsADirectoryError):
        raise UsageError(f"{path}: {what} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{path}: invalid TOML: {exc}") from None
    return _from_dict(cls, data, str(path))


C = typing.TypeVar("C")


@dataclass(frozen=True)
class Override:
    """One requested config change and where it came from: `--set`, a flag, or a caller's dict."""

    key: str  # dotted path, e.g. "sync.control_rate_hz" or "robot_log.columns.effector_x"
    value: Any
    source: str = "--set"

    def __str__(self) -> str:
        return f"{self.key}={_show(self.value)} ({self.source})"

    def to_dict(self) -> dict[str, Any]:
        return {"key": self.key, "value": self.value, "source": self.source}


def _show(value: Any) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def describe_overrides(overrides: list[Override]) -> str:
    """The run-summary echo: ``sync.control_rate_hz=5 (--set), camera.latency=auto (--camera-latency)``."""
    return ", ".join(str(o) for o in overrides)


def gather_overrides(set_items: list[str], flags: list[Override]) -> list[Override]:
    """`--set` items first, then each flag that was given (value not None): a given flag wins over a `--set`
    of the same key, a flag left at its default never hides one."""
    chosen = {o.key: o for o in parse_set_option(set_items)}
    for flag in flags:
        if flag.value is None:
            continue
        shadowed = flag.key in chosen
        chosen[flag.key] = dataclasses.replace(flag, source=f"{flag.source}, over --set") if shadowed else flag
    return list(chosen.values())


def apply_overrides(config: C, overrides: dict[str, Any] | list[Override], where: str = "") -> C:
    """A copy of any config dataclass (a Pipeline, a TrainConfig) with dotted keys replaced.

    Keys may descend into dict-valued fields (``robot_log.columns.effector_x``). Each value is checked
    against its field's type, enum and range before it lands, so an error names the key and its source.
    """
    items = [Override(k, v, "override") for k, v in overrides.items()] if isinstance(overrides, dict) else overrides
    cls = type(config)
    data = dataclasses.asdict(config)  # type: ignore[call-overload]
    for o in items:
        _set_path(cls, data, o)
    return _from_dict(cls, data, where or f"{cls.__name__} (with overrides)")


def _set_path(cls: type, data: dict[str, Any], o: Override) -> None:
    """Walk `o.key` through dataclass fields and dict entries, check the value, store it in `data`."""
    where = f"{o.key} (from {o.source})"
    parts = o.key.split(".")
    tp: Any = cls
    owner: type | None = None
    node = data
    for i, part in enumerate(parts):
        if i:
            node = node.setdefault(parts[i - 1], {})
        if dataclasses.is_dataclass(tp):
            hints = typing.get_type_hints(tp)
            if part not in {f.name for f in dataclasses.fields(tp)}:
                raise UsageError(f"{where}: unknown key {part!r}; known keys: {sorted(hints)}")
            owner, tp = tp, hints[part]
        elif typing.get_origin(tp) is dict:
            owner, tp = None, typing.get_args(tp)[1]
        else:
            raise UsageError(f"{where}: {parts[i - 1]!r} is a value, not a table")
    if dataclasses.is_dataclass(tp) and isinstance(o.value, dict):  # a whole section: merged key by key
        _check_type({**node[parts[-1]], **o.value}, tp, where)
        node[parts[-1]] = {**node[parts[-1]], **o.value}
        return
    value = _check_type(o.value, tp, where)
    node[parts[-1]] = _check_value(owner, parts[-1], value, where) if owner is not None else value


def parse_set_option(items: list[str]) -> list[Override]:
    """`--set key.sub=value` strings -> overrides; values are parsed as TOML values when possible."""
    out: list[Override] = []
    for item in items:
        if "=" not in item:
            raise UsageError(f"--set {item!r}: expected KEY=VALUE")
        key, raw = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        out.append(Override(key.strip(), value, "--set"))
    return out
