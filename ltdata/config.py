"""Typed pipeline definitions: the defaults, strict TOML loading and dotted CLI overrides.

A pipeline definition (``pipelines/*.toml``) describes one setup (rates, sizes, latency, column
names). Unknown keys are errors so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from . import schema as _schema
from .errors import LtdataError


@dataclass
class RobotLogConfig:
    """The ~100 Hz robot log: its rate, time unit and how its columns map onto ours."""

    rate_hz: float = 100.0
    time_unit: str = "auto"  # s | ms | us | ns | auto (picked from rate_hz)
    # canonical name -> raw column name (or dotted field path inside an MCAP message)
    columns: dict[str, str] = field(default_factory=dict)
    gap_tolerance_s: float = 0.05  # a larger hole between two log rows breaks the episode
    mcap_topic: str = ""  # "" = the only topic in the file


@dataclass
class CameraConfig:
    """The cameras: nominal rate and size, receive-time unit and the latency model."""

    rate_hz: float = 30.0
    width: int = 640
    height: int = 360
    time_unit: str = "auto"
    latency: str = "0.08"  # seconds, or "auto" to estimate from the data
    latency_default_s: float = 0.08  # with "auto": used where no estimate can be trusted
    hardware_clock: bool = True  # use hardware frame times from the sidecar when present


@dataclass
class LatencyEstimationConfig:
    """`--camera-latency auto`: cross-correlate effector speed with image motion energy."""

    min_s: float = 0.0
    max_s: float = 0.5
    max_stderr_s: float = 0.005  # confidence: spread of the per-block lags / sqrt(blocks)
    blocks: int = 6
    diff_threshold: int = 20  # grey levels; smaller differences are codec noise and shading
    change_smooth_s: float = 0.09  # box smoothing before the rates of change are taken
    width: int = 160  # motion energy is computed on a grey image about this wide


@dataclass
class SyncConfig:
    """The tick grid and frame choice of the pseudo-synchronous output."""

    control_rate_hz: float = 5.0
    frame_choice: Literal["latest", "nearest"] = "latest"
    frame_tolerance_s: float = 0.0  # 0 = one camera frame period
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
            raise LtdataError(f"{where}: expected a table, got {value!r}")
        return _from_dict(tp, value, where)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise LtdataError(f"{where}: {value!r} is not one of {list(typing.get_args(tp))}")
        return value
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            try:
                return _check_type(value, arg, where)
            except LtdataError:
                continue
        raise LtdataError(f"{where}: {value!r} does not match {tp}")
    if origin is dict:
        if not isinstance(value, dict):
            raise LtdataError(f"{where}: expected a table, got {value!r}")
        kt, vt = typing.get_args(tp)
        return {_check_type(k, kt, where): _check_type(v, vt, f"{where}.{k}") for k, v in value.items()}
    if origin is list:
        if not isinstance(value, list):
            raise LtdataError(f"{where}: expected a list, got {value!r}")
        (it,) = typing.get_args(tp)
        return [_check_type(v, it, f"{where}[{i}]") for i, v in enumerate(value)]
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise LtdataError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise LtdataError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is str:
        if isinstance(value, bool):
            raise LtdataError(f"{where}: expected a string, got {value!r}")
        return str(value) if isinstance(value, (int, float)) else _expect(value, str, where)
    if tp is bool:
        return _expect(value, bool, where)
    if tp is type(None):
        return _expect(value, type(None), where)
    raise LtdataError(f"{where}: unsupported type {tp}")


def _expect(value: Any, tp: type, where: str) -> Any:
    if not isinstance(value, tp):
        raise LtdataError(f"{where}: expected {tp.__name__}, got {value!r}")
    return value


def _from_dict(cls: type, data: dict[str, Any], where: str) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise LtdataError(f"{where}: unknown key(s) {unknown}; known keys: {sorted(names)}")
    kwargs = {k: _check_type(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    return cls(**kwargs)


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
            raise LtdataError(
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
        raise LtdataError(f"{path}: {what} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise LtdataError(f"{path}: invalid TOML: {exc}") from None
    return _from_dict(cls, data, str(path))


def apply_overrides(pipeline: Pipeline, overrides: dict[str, Any]) -> Pipeline:
    """Return a copy with dotted keys replaced, e.g. ``{"sync.control_rate_hz": 10}``."""
    data = pipeline.to_dict()
    for dotted, value in overrides.items():
        if value is None:
            continue
        node = data
        *parents, leaf = dotted.split(".")
        for key in parents:
            if not isinstance(node.get(key), dict):
                raise LtdataError(f"override {dotted!r}: no section {key!r}")
            node = node[key]
        if leaf not in node:
            raise LtdataError(f"override {dotted!r}: unknown key {leaf!r}")
        node[leaf] = value
    return parse_pipeline(data, where="pipeline (with overrides)")


def parse_set_option(items: list[str]) -> dict[str, Any]:
    """`--set key.sub=value` strings -> overrides; values are parsed as TOML scalars when possible."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise LtdataError(f"--set {item!r}: expected KEY=VALUE")
        key, raw = item.split("=", 1)
        try:
            out[key.strip()] = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = raw
    return out
