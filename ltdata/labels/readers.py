"""Label files -> one normalized Arrow table of raw labels (no mapping, no cleaning yet).

Native files (CSV, JSON Lines, Parquet) have one label per row::

    episode_id, start, end, instruction [, unit] [, annotator] [, label_id]

The time unit is never guessed: ``start_s``/``end_s`` (seconds on the primary camera's video
timeline, from the first frame) or ``start_frame``/``end_frame`` (0-based frame numbers of that
video) name it in the header, or a ``unit`` column says ``s`` or ``frame`` per row, or the caller
passes one for plain ``start``/``end``. Label Studio exports (``.json``) are read by
``label_studio.read_export``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..errors import RejectError
from ..schema import Reason, Reject

STAGE = "relabel-join"
UNITS = {"s": "s", "sec": "s", "seconds": "s", "frame": "frame", "frames": "frame"}

# What every reader returns (times still in their unit; frames 0-based).
LABEL_INPUT_SCHEMA = pa.schema([
    ("episode_id", pa.string()),
    ("start", pa.float64()),
    ("end", pa.float64()),
    ("unit", pa.string()),  # "s" | "frame" | null (no unit: rejected)
    ("instruction_raw", pa.string()),
    ("annotator", pa.string()),
    ("label_id", pa.string()),
    ("source_file", pa.string()),
    ("source_row", pa.int64()),
])
_TEXT_COLUMNS = ("episode_id", "instruction", "annotator", "label_id", "unit")


@dataclass
class LabelFile:
    """One label file read: its labels plus file-level rejects (a file that cannot be read at all)."""

    path: Path
    labels: pa.Table
    rejects: list[Reject] = field(default_factory=list)


def detect_format(path: Path) -> str:
    suffix = path.suffix.lower()
    fmt = {".csv": "csv", ".tsv": "csv", ".jsonl": "jsonl", ".ndjson": "jsonl", ".parquet": "parquet", ".json": "label-studio"}.get(suffix)
    if fmt is None:
        raise RejectError(STAGE, str(path), "", Reason.UNREADABLE,
                          "unknown label file type (use .csv, .jsonl, .parquet, or a Label Studio .json export)")
    return fmt


def _read_raw(path: Path, fmt: str) -> pa.Table:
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
            return pjson.read_json(path, read_options=pjson.ReadOptions(use_threads=False),
                                   parse_options=pjson.ParseOptions(explicit_schema=schema, unexpected_field_behavior="infer"))
        import pyarrow.parquet as pq

        return pq.read_table(path, use_threads=False)
    except (pa.ArrowInvalid, OSError, ValueError) as exc:
        raise RejectError(STAGE, str(path), "", Reason.UNREADABLE, f"cannot read {fmt}: {exc}") from None


def _times(table: pa.Table, name: str, path: Path) -> pa.Array:
    col = table.column(name)
    try:
        return pc.cast(col, pa.float64()).combine_chunks()
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError):
        raise RejectError(STAGE, str(path), "", Reason.UNREADABLE, f"column {name!r} is not numeric ({col.type})") from None


def _text(table: pa.Table, name: str) -> pa.Array:
    if name not in table.column_names:
        return pa.nulls(table.num_rows, pa.string())
    return pc.cast(table.column(name), pa.string()).combine_chunks()


def _optional(table: pa.Table, name: str) -> pa.Array:
    """An optional text column; empty strings (blank CSV cells) count as missing."""
    col = _text(table, name)
    return pc.if_else(pc.equal(col, ""), pa.scalar(None, pa.string()), col)


def read_native(path: Path, fmt: str, default_unit: str = "") -> pa.Table:
    """A native label file as LABEL_INPUT_SCHEMA rows (vectorized; no per-row Python)."""
    table = _read_raw(path, fmt)
    cols = set(table.column_names)
    if {"start_s", "end_s"} <= cols:
        start, end, unit = _times(table, "start_s", path), _times(table, "end_s", path), pa.repeat("s", table.num_rows)
    elif {"start_frame", "end_frame"} <= cols:
        start, end, unit = _times(table, "start_frame", path), _times(table, "end_frame", path), pa.repeat("frame", table.num_rows)
    elif {"start", "end"} <= cols:
        start, end = _times(table, "start", path), _times(table, "end", path)
        if "unit" in cols:
            raw_unit = pc.utf8_lower(pc.utf8_trim_whitespace(_text(table, "unit")))
            keys = pa.array(list(UNITS), pa.string())
            unit = pc.take(pa.array(list(UNITS.values()), pa.string()), pc.index_in(raw_unit, keys))
        elif default_unit:
            unit = pa.repeat(UNITS[default_unit], table.num_rows)
        else:
            raise RejectError(STAGE, str(path), "", Reason.BAD_TIME_UNIT,
                              "columns start/end have no unit: add a 'unit' column (s|frame), name them start_s/end_s "
                              "or start_frame/end_frame, or pass --time-unit")
    else:
        raise RejectError(STAGE, str(path), "", Reason.MISSING_COLUMN,
                          f"needs start/end (or start_s/end_s, start_frame/end_frame) columns; has {sorted(cols)}")
    for need in ("episode_id", "instruction"):
        if need not in cols:
            raise RejectError(STAGE, str(path), "", Reason.MISSING_COLUMN, f"missing column {need!r}; has {sorted(cols)}")
    n = table.num_rows
    return pa.Table.from_arrays(
        [_text(table, "episode_id"), start, end, unit.cast(pa.string()), _text(table, "instruction"),
         _optional(table, "annotator"), _optional(table, "label_id"), pa.repeat(str(path), n).cast(pa.string()),
         pa.array(np.arange(n, dtype=np.int64))],
        schema=LABEL_INPUT_SCHEMA,
    )


def read_label_file(path: Path, default_unit: str = "") -> LabelFile:
    """Any supported label file; an unreadable file becomes one file-level reject."""
    path = Path(path).resolve()
    try:
        if not path.is_file():
            raise RejectError(STAGE, str(path), "", Reason.MISSING_FILE, "label file not found")
        fmt = detect_format(path)
        if fmt == "label-studio":
            from .label_studio import read_export

            labels, rejects = read_export(path)
            return LabelFile(path, labels, rejects)
        return LabelFile(path, read_native(path, fmt, default_unit))
    except RejectError as exc:
        return LabelFile(path, LABEL_INPUT_SCHEMA.empty_table(), [exc.reject])
