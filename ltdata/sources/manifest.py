"""The raw-episode manifest (docs/raw-format.md) as a pydantic model.

A manifest comes from outside, so every field is typed and checked here, once: a malformed one is a
single reject naming the field (``cameras[1].name: ...``), never a traceback further in. Ids and
camera names become paths, so they follow the one rule of ``ltdata/ids.py`` (``invalid_id``);
everything else wrong is ``bad_manifest``. The JSON itself is read strictly: no NaN/Infinity, no
repeated keys, bounded size and nesting.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, field_validator
from pydantic_core import PydanticCustomError

from ..errors import RejectError
from ..ids import id_problem
from ..schema import RAW_FORMAT, RAW_VERSION, Reason, Stage

STAGE = Stage.INGEST
ROBOT_LOG_FORMATS = ("parquet", "csv", "jsonl", "mcap")
MAX_MANIFEST_BYTES = 4 << 20
MAX_LATENCY_MS = 10_000.0
_SHOWN_ERRORS = 4


def _safe_name(what: str):
    def check(value: Any) -> Any:
        problem = id_problem(value)
        if problem is not None:
            raise PydanticCustomError("invalid_id", "{what} {problem}", {"what": what, "problem": problem})
        return value

    return BeforeValidator(check)


def _path_text(value: str) -> str:
    if not value:
        raise ValueError("must not be empty")
    if "\x00" in value:
        raise ValueError("holds a NUL character")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError(f"{value.encode('utf-8', 'backslashreplace').decode()!r} is not valid UTF-8") from None
    return value


def _number(value: Any) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"must be a number, got {type(value).__name__} {value!r:.40}")
    if not math.isfinite(value):
        raise ValueError(f"must be finite, got {value!r}")
    return value


PathText = Annotated[str, AfterValidator(_path_text)]
Number = Annotated[Any, AfterValidator(_number)]


def _latency_ms(value: Any) -> float:
    value = _number(value)
    if not 0 <= value <= MAX_LATENCY_MS:
        raise ValueError(f"must lie in [0, {MAX_LATENCY_MS:g}] ms, got {value!r}")
    return float(value)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class RobotLogEntry(_Strict):
    path: PathText
    format: Literal["parquet", "csv", "jsonl", "mcap"] | None = None  # None: from the file suffix
    topic: str = ""

    def resolved_format(self) -> str:
        return self.format or Path(self.path).suffix.lstrip(".").lower()


class CameraEntry(_Strict):
    name: Annotated[str, _safe_name("camera name")]
    path: PathText
    frame_times: PathText | None = None
    primary: bool = False
    start_time: Number | None = None
    latency_ms: Annotated[Any, AfterValidator(_latency_ms)] | None = None


class Manifest(_Strict):
    format: Literal["ltdata-raw"]
    version: int
    episode_id: Annotated[str, _safe_name("episode id")]
    robot_id: str = ""
    operator: str = ""
    prompts: list[str] = Field(default_factory=list)
    time_unit: Literal["s", "ms", "us", "ns", "auto"] | None = None
    robot_log: RobotLogEntry
    cameras: list[CameraEntry] = Field(min_length=1)
    extra: dict[str, Any] = Field(default_factory=dict)

    @field_validator("version")
    @classmethod
    def _readable_version(cls, value: int) -> int:
        if not 1 <= value <= RAW_VERSION:
            raise ValueError(f"raw format version {value} is not one this ltdata reads (1..{RAW_VERSION})")
        return value

    @field_validator("robot_log")
    @classmethod
    def _log_format(cls, value: RobotLogEntry) -> RobotLogEntry:
        if value.resolved_format() not in ROBOT_LOG_FORMATS:
            raise ValueError(f"format {value.resolved_format()!r} (from the path) is not one of {ROBOT_LOG_FORMATS}; "
                             "set robot_log.format")
        return value

    @field_validator("cameras")
    @classmethod
    def _one_name_one_primary(cls, value: list[CameraEntry]) -> list[CameraEntry]:
        first: dict[str, int] = {}
        for i, cam in enumerate(value):
            if cam.name in first:
                raise ValueError(f"cameras[{i}].name {cam.name!r} repeats cameras[{first[cam.name]}].name "
                                 "(camera names must be unique)")
            first[cam.name] = i
        primaries = [i for i, cam in enumerate(value) if cam.primary]
        if len(primaries) > 1:
            raise ValueError(f"more than one primary camera (cameras{primaries})")
        return value


def _where(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "manifest"


def _message(err: dict[str, Any]) -> str:
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] in ("missing", "extra_forbidden"):
        return msg.lower() + (" (free fields belong under extra)" if err["type"] == "extra_forbidden" else "")
    if err["type"] in ("invalid_id", "value_error"):
        return msg
    return f"{msg}, got {err.get('input')!r:.60}"


def _reject(path: Path, exc: ValidationError) -> RejectError:
    errors = exc.errors(include_url=False)
    invalid_id = [e for e in errors if e["type"] == "invalid_id"]
    shown = (invalid_id or errors)[:_SHOWN_ERRORS]
    text = "; ".join(f"{_where(e['loc'])}: {_message(e)}" for e in shown)
    if len(errors) > len(shown):
        text += f" (and {len(errors) - len(shown)} more)"
    reason = Reason.INVALID_ID if invalid_id else Reason.BAD_MANIFEST
    record = _where(shown[0]["loc"])
    return RejectError(STAGE, str(path), record, reason, text)


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON (write null or a number)")


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"key {key!r} appears twice in one object")
        out[key] = value
    return out


def parse_manifest(path: Path, data: bytes) -> Manifest:
    """The validated manifest read from `data` (the bytes of `path`); a RejectError names what is wrong."""
    def bad(message: str) -> RejectError:
        return RejectError(STAGE, str(path), "manifest", Reason.BAD_MANIFEST, message)

    if len(data) > MAX_MANIFEST_BYTES:
        raise bad(f"manifest is {len(data)} bytes (at most {MAX_MANIFEST_BYTES})")
    try:
        obj = json.loads(data.decode("utf-8"), parse_constant=_no_constant, object_pairs_hook=_unique_keys)
    except UnicodeDecodeError as exc:
        raise bad(f"manifest is not UTF-8: {exc}") from None
    except (ValueError, RecursionError) as exc:  # JSONDecodeError is a ValueError
        raise bad(f"manifest is not valid JSON: {str(exc)[:200]}") from None
    if not isinstance(obj, dict):
        raise bad(f"manifest must be a JSON object, got {type(obj).__name__}")
    if obj.get("format") != RAW_FORMAT:
        raise bad(f"not an ltdata raw manifest (format must be {RAW_FORMAT!r}, got {obj.get('format')!r:.40})")
    try:
        return Manifest.model_validate(obj)
    except ValidationError as exc:
        raise _reject(path, exc) from None
