"""Label files -> one normalized Arrow table of raw labels (no mapping, no cleaning yet).

Native files (CSV, JSON Lines, Parquet) have one label per row::

    episode_id, start, end, instruction [, unit] [, annotator] [, label_id]

The time unit is never guessed: ``start_s``/``end_s`` (seconds on the primary camera's video
timeline, from the first frame) or ``start_frame``/``end_frame`` (0-based frame numbers of that
video) name it in the header, or a ``unit`` column says ``s`` or ``frame`` per row, or the caller
passes one for plain ``start``/``end``. Label Studio exports (``.json``) are read by
``label_studio.read_export``.

Each row must fit the ``labels.models.NativeLabel`` model. A file whose columns already have the
right types (nearly every file) is checked and converted column by column; a file where some cell
does not fit (``"abc"`` in a time column, a number where text belongs) goes row by row through the
model, so only those rows are rejected (``bad_range`` for a time, ``bad_label`` for another field).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..errors import RejectError
from ..schema import Reason, Reject
from .input import LABEL_INPUT_SCHEMA, STAGE, LabelFile
from .label_studio import read_export

UNITS = {"s": "s", "sec": "s", "seconds": "s", "frame": "frame", "frames": "frame"}
_TEXT_COLUMNS = ("episode_id", "instruction", "annotator", "label_id", "unit")


def detect_format(path: Path) -> str:
    suffix = path.suffix.lower()
    fmt = {".csv": "csv", ".tsv": "csv", ".jsonl": "jsonl", ".ndjson": "jsonl", ".parquet": "parquet",
           ".json": "label-studio"}.get(suffix)
    if fmt is None:
        raise RejectError(STAGE, str(path), "", Reason.UNREADABLE,
                          "unknown label file type (use .csv, .jsonl, .parquet, or a Label Studio .json export)")
    return fmt


@dataclass(frozen=True)
class _Layout:
    """Which columns of a native file hold the times, and in which unit (the header says, never a guess)."""

    start: str
    end: str
    unit: str  # "s" | "frame" for the whole file, "" = per row from the `unit` column


def _layout(cols: list[str], path: Path, default_unit: str) -> _Layout:
    have = set(cols)
    if {"start_s", "end_s"} <= have:
        layout = _Layout("start_s", "end_s", "s")
    elif {"start_frame", "end_frame"} <= have:
        layout = _Layout("start_frame", "end_frame", "frame")
    elif {"start", "end"} <= have:
        if "unit" not in have and not default_unit:
            raise RejectError(STAGE, str(path), "", Reason.BAD_TIME_UNIT,
                              "columns start/end have no unit: add a 'unit' column (s|frame), name them start_s/end_s "
                              "or start_frame/end_frame, or pass --time-unit")
        layout = _Layout("start", "end", "" if "unit" in have else UNITS[default_unit])
    else:
        raise RejectError(STAGE, str(path), "", Reason.MISSING_COLUMN,
                          f"needs start/end (or start_s/end_s, start_frame/end_frame) columns; has {sorted(have)}")
    for need in ("episode_id", "instruction"):
        if need not in have:
            raise RejectError(STAGE, str(path), "", Reason.MISSING_COLUMN,
                              f"missing column {need!r}; has {sorted(have)}")
    return layout


class _BadLine:
    """A JSON Lines line that is not JSON (kept in its place so row numbers stay those of the file)."""

    def __init__(self, error: str):
        self.error = error


def _jsonl_rows(path: Path) -> list[Any]:
    """Every non-blank line of a JSON Lines file, parsed on its own (for files Arrow cannot type)."""
    rows: list[Any] = []
    with path.open("r", encoding="utf-8", errors="surrogateescape") as fh:
        for line in fh:
            if not line.strip():
                continue
            try:
                rows.append(json.loads(line))
            except (ValueError, RecursionError) as exc:
                rows.append(_BadLine(f"not a JSON object: {exc}"))
    return rows


def _read_raw(path: Path, fmt: str) -> pa.Table | list[Any]:
    """The file as an Arrow table, or (JSON Lines Arrow cannot type, e.g. a number where text belongs)
    as parsed rows for the row-by-row path."""
    try:
        if fmt == "csv":
            import pyarrow.csv as pcsv

            head = path.open("r", encoding="utf-8", errors="replace").readline()
            delimiter = "\t" if path.suffix.lower() == ".tsv" else ","
            names = [c.strip() for c in head.rstrip("\r\n").split(delimiter)]
            types = {c: pa.string() for c in names if c in _TEXT_COLUMNS}
            return pcsv.read_csv(path, parse_options=pcsv.ParseOptions(delimiter=delimiter, newlines_in_values=True),
                                 convert_options=pcsv.ConvertOptions(column_types=types, strings_can_be_null=False),
                                 read_options=pcsv.ReadOptions(use_threads=False))
        if fmt == "jsonl":
            import pyarrow.json as pjson

            schema = pa.schema([(c, pa.string()) for c in _TEXT_COLUMNS])
            try:
                return pjson.read_json(path, read_options=pjson.ReadOptions(use_threads=False),
                                       parse_options=pjson.ParseOptions(explicit_schema=schema,
                                                                        unexpected_field_behavior="infer"))
            except pa.ArrowInvalid:
                return _jsonl_rows(path)
        import pyarrow.parquet as pq

        return pq.read_table(path, use_threads=False)
    except (pa.ArrowInvalid, OSError, ValueError) as exc:
        raise RejectError(STAGE, str(path), "", Reason.UNREADABLE, f"cannot read {fmt}: {exc}") from None


_TYPED = pa.schema([("episode_id", pa.string()), ("start", pa.float64()), ("end", pa.float64()), ("unit", pa.string()),
                    ("instruction", pa.string()), ("annotator", pa.string()), ("label_id", pa.string()),
                    ("source_row", pa.int64())])


def _is_text(tp: pa.DataType) -> bool:
    return (pa.types.is_string(tp) or pa.types.is_large_string(tp) or pa.types.is_null(tp)
            or (pa.types.is_dictionary(tp) and pa.types.is_string(tp.value_type)))


def _is_time(tp: pa.DataType) -> bool:
    return pa.types.is_integer(tp) or pa.types.is_floating(tp) or pa.types.is_decimal(tp) or _is_text(tp)


def _typed(table: pa.Table, layout: _Layout) -> pa.Table | None:
    """The vectorized path: whole columns of the right types (NativeLabel's rule, column by column).
    None when some cell does not fit (a text time that is not a number, a number where text belongs):
    the file then goes row by row so only those rows are rejected."""
    n = table.num_rows
    cols: dict[str, pa.Array] = {}
    for name, column in (("start", layout.start), ("end", layout.end)):
        col = table.column(column)
        if not _is_time(col.type):
            return None
        try:
            cols[name] = pc.cast(col, pa.float64()).combine_chunks()
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
            return None
    for name in _TEXT_COLUMNS:
        if name not in table.column_names:
            cols[name] = pa.nulls(n, pa.string())
        elif _is_text(table.column(name).type):
            cols[name] = pc.cast(table.column(name), pa.string()).combine_chunks()
        else:
            return None
    cols["source_row"] = pa.array(np.arange(n, dtype=np.int64))
    return pa.table({f.name: cols[f.name] for f in _TYPED}, schema=_TYPED)


def _validated(rows: list[Any], layout: _Layout, path: Path) -> tuple[pa.Table, list[Reject]]:
    """The row-by-row path: each row through the NativeLabel model; a bad cell rejects its row only."""
    from pydantic import ValidationError  # only files that need it pay for the models (~0.1-0.3 s)

    from .models import TIME_FIELDS, NativeLabel, problem

    out: dict[str, list[Any]] = {f.name: [] for f in _TYPED}
    rejects: list[Reject] = []
    column_of = {"start": layout.start, "end": layout.end}
    for i, raw in enumerate(rows):
        if isinstance(raw, _BadLine) or not isinstance(raw, dict):
            reason = Reason.UNREADABLE if isinstance(raw, _BadLine) else Reason.BAD_LABEL
            message = raw.error if isinstance(raw, _BadLine) else f"row is {type(raw).__name__}, not an object"
            rejects.append(Reject(STAGE, str(path), f"row {i}", reason.value, message))
            continue
        values = {name: raw.get(column_of.get(name, name)) for name in NativeLabel.model_fields}
        try:
            label = NativeLabel.model_validate(values)
        except ValidationError as exc:
            field_name, message = problem(exc, rename=column_of)
            reason = Reason.BAD_RANGE if field_name in column_of.values() else Reason.BAD_LABEL
            label_id = raw.get("label_id")
            record = f"row {i}" + (f" ({label_id})" if isinstance(label_id, str) and label_id else "")
            rejects.append(Reject(STAGE, str(path), record, reason.value, message))
            continue
        for name in _TYPED.names[:-1]:
            value = getattr(label, name)
            out[name].append(math.nan if value is None and name in TIME_FIELDS else value)
        out["source_row"].append(i)
    return pa.table(out, schema=_TYPED), rejects


def _unit(typed: pa.Table, layout: _Layout) -> pa.Array:
    if layout.unit:
        return pa.repeat(layout.unit, typed.num_rows).cast(pa.string())
    raw_unit = pc.utf8_lower(pc.utf8_trim_whitespace(typed.column("unit")))
    keys = pa.array(list(UNITS), pa.string())
    return pc.take(pa.array(list(UNITS.values()), pa.string()), pc.index_in(raw_unit, keys)).combine_chunks()


def _optional(col: pa.ChunkedArray) -> pa.Array:
    """An optional text column; empty strings (blank CSV cells) count as missing."""
    return pc.if_else(pc.equal(col, ""), pa.scalar(None, pa.string()), col).combine_chunks()


def read_native(path: Path, fmt: str, default_unit: str = "") -> tuple[pa.Table, list[Reject]]:
    """A native label file as LABEL_INPUT_SCHEMA rows, plus the rows rejected for a malformed cell.

    Files whose columns have the right types (nearly all) are converted whole (vectorized);
    any other file goes row by row through the NativeLabel model."""
    raw = _read_raw(path, fmt)
    rows = raw if isinstance(raw, list) else None
    cols = raw.column_names if rows is None else list(dict.fromkeys(k for r in rows if isinstance(r, dict) for k in r))
    layout = _layout(cols, path, default_unit)
    typed = _typed(raw, layout) if rows is None else None
    rejects: list[Reject] = []
    if typed is None:
        typed, rejects = _validated(rows if rows is not None else raw.to_pylist(), layout, path)
    n = typed.num_rows
    table = pa.Table.from_arrays(
        [typed.column("episode_id").combine_chunks(), typed.column("start").combine_chunks(),
         typed.column("end").combine_chunks(), _unit(typed, layout), typed.column("instruction").combine_chunks(),
         _optional(typed.column("annotator")), _optional(typed.column("label_id")),
         pa.repeat(str(path), n).cast(pa.string()), typed.column("source_row").combine_chunks()],
        schema=LABEL_INPUT_SCHEMA,
    )
    return table, rejects


def read_label_file(path: Path, default_unit: str = "") -> LabelFile:
    """Any supported label file; an unreadable file becomes one file-level reject."""
    path = Path(path).resolve()
    try:
        if not path.is_file():
            raise RejectError(STAGE, str(path), "", Reason.MISSING_FILE, "label file not found")
        fmt = detect_format(path)
        if fmt == "label-studio":
            labels, rejects = read_export(path)
            return LabelFile(path, labels, rejects)
        labels, rejects = read_native(path, fmt, default_unit)
        return LabelFile(path, labels, rejects)
    except RejectError as exc:
        return LabelFile(path, LABEL_INPUT_SCHEMA.empty_table(), [exc.reject])
