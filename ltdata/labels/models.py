"""The documented label formats as pydantic models, so a malformed record is a reject that names its field.

Two formats (docs/labels.md): native rows (CSV, JSON Lines, Parquet: one label per row) and the
Label Studio JSON export of the labeling config ``export-tasks`` writes. The models say what each
field may hold; value rules that need the store (known episode, times inside the video, text
after cleaning) stay in relabel-join, which applies them to whole batches.

Label Studio exports are validated level by level (task, annotation, result item, its value) so
one malformed item rejects only itself: a task whose ``annotations`` is not a list loses that task,
a result without ``value`` loses that region, and the rest of the file is still joined.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    StrictStr,
    ValidationError,
)


def _utf8(value: str) -> str:
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("is not valid Unicode text (a lone surrogate escape)") from None
    return value


def _ref(value: Any) -> Any:
    """Label Studio ids (task, annotation, region, user) are numbers or strings."""
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise ValueError(f"must be a number or a string, got {type(value).__name__}")
    if isinstance(value, str):
        _utf8(value)
    return value


def _time(value: Any) -> float:
    """A label time: a number, or (CSV cells) a string holding one. NaN, inf and range are checked later."""
    if isinstance(value, bool):
        raise ValueError("must be a number, got a boolean")
    if isinstance(value, str):
        try:
            value = float(value.strip())
        except ValueError:
            raise ValueError(f"must be a number, got {value[:40]!r}") from None
    if isinstance(value, int):
        value = float(value) if abs(value) < 2**1023 else math.inf  # an overflowing integer is out of range
    if not isinstance(value, float):
        raise ValueError(f"must be a number, got {type(value).__name__}")
    return value


def _annotator(value: Any) -> str | None:
    """``completed_by``: a user id, or a user object whose email (else id) names the annotator."""
    if isinstance(value, dict):
        value = value.get("email") or value.get("id")
    return None if value is None else str(_ref(value))


def _lines(value: Any) -> list[Any]:
    """A textarea's ``text``: a list of lines or one string; null lines are dropped."""
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if not isinstance(value, list):
        raise ValueError(f"must be a list of lines or a string, got {type(value).__name__}")
    return [v for v in value if v is not None]


Text = Annotated[StrictStr, AfterValidator(_utf8)]
Ref = Annotated[Any, AfterValidator(_ref)]
Time = Annotated[float, BeforeValidator(_time)]


class _Model(BaseModel):
    model_config = ConfigDict(strict=True, extra="ignore", frozen=True)


# ---------------------------------------------------------------------------- native rows


class NativeLabel(_Model):
    """One row of a native label file. Time columns are mapped to ``start``/``end`` before validation
    (the header names the unit); blank optional cells arrive as None."""

    episode_id: Text | None = None  # None: unknown_episode
    start: Time | None = None  # None (an empty cell): bad_range
    end: Time | None = None
    instruction: Text | None = None  # None: empty_text
    unit: Text | None = None
    annotator: Text | None = None
    label_id: Text | None = None


TIME_FIELDS = ("start", "end")


# ---------------------------------------------------------------------------- Label Studio export


class LSTaskData(_Model):
    episode_id: Text | None = None  # written by export-tasks; None: unknown_episode


class LSTask(_Model):
    id: Ref | None = None
    data: LSTaskData | None = None  # None (or no episode_id in it): unknown_episode
    annotations: list[Any] | None = None


class LSAnnotation(_Model):
    id: Ref | None = None
    completed_by: Annotated[str | None, BeforeValidator(_annotator)] = None
    was_cancelled: StrictBool | None = None
    result: list[Any] | None = None


class LSResult(_Model):
    """A result item of any type; only ``timelinelabels`` and ``textarea`` values are read."""

    id: Ref | None = None
    type: Text
    value: dict[str, Any]


class LSRange(_Model):
    start: Time  # 1-based inclusive frame numbers
    end: Time


class LSTimeline(_Model):
    ranges: list[Any] = Field(min_length=1)  # each an LSRange, validated alone (a bad range rejects only itself)


class LSText(_Model):
    text: Annotated[list[Text], BeforeValidator(_lines)] = []  # lines, joined with a space

    def joined(self) -> str | None:
        """The command, or None when there is none (``"text": null`` is no text, never the word "None")."""
        return " ".join(self.text) if self.text else None


def problem(exc: ValidationError, prefix: str = "", rename: dict[str, str] | None = None) -> tuple[str, str]:
    """(dotted path of the first bad field, one-line message) of a validation error; `rename` maps
    model fields to the names the file uses (e.g. start -> start_s)."""
    err = exc.errors(include_url=False)[0]
    path = prefix
    loc = list(err["loc"])
    if rename and loc and loc[0] in rename:
        loc[0] = rename[loc[0]]
    for part in loc:
        path += f"[{part}]" if isinstance(part, int) else (f".{part}" if path else str(part))
    value = err.get("input")
    shown = f" (got {type(value).__name__} {value!r:.60})" if err["type"] not in ("missing", "value_error") else ""
    message = err["msg"].removeprefix("Value error, ")
    extra = f" (and {exc.error_count() - 1} more)" if exc.error_count() > 1 else ""
    return path or "record", f"{path or 'record'}: {message}{shown}{extra}"
