"""Strict, typed config values: TOML tables, `--set` items and command-line flags all become config
dataclasses (a Pipeline, a TrainConfig, any other) through one checker.

Each value is checked against its field's type, enum (Literal) and range (`VALUE_CHECKS`) before it
lands, so an error names the key and where the value came from; unknown keys are errors, so a typo
never silently falls back to a default. `gather_overrides` lets a flag win over a `--set` of the same
key only when the flag was given.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from . import schema as _schema
from .errors import UsageError

__all__ = ["VALUE_CHECKS", "Override", "Range", "apply_overrides", "describe_overrides", "gather_overrides",
           "load_toml_dataclass", "parse_dataclass", "parse_set_option"]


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


def parse_dataclass(cls: type, data: dict[str, Any], where: str) -> Any:
    """Strict, typed construction of any config dataclass (train and policy configs use it too)."""
    return _from_dict(cls, data, where)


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
