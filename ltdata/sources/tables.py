"""Tabular raw files (Parquet, CSV, JSON Lines, MCAP) -> named numpy columns, and time units.

Readers turn library exceptions into `RejectError`s that name the file and the reason.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ..errors import RejectError
from ..extras import MissingExtraError, require_extra
from ..schema import NS_PER_S, TIME_UNITS, Reason, Stage

STAGE = Stage.INGEST


def read_table(path: Path, fmt: str, *, topic: str = "") -> pa.Table:
    if not path.exists():
        raise RejectError(STAGE, str(path), "", Reason.MISSING_FILE, "file not found")
    try:
        if fmt == "parquet":
            import pyarrow.parquet as pq

            return pq.ParquetFile(path).read()  # lighter than read_table's dataset machinery
        if fmt == "csv":
            import pyarrow.csv as pcsv

            return pcsv.read_csv(path)
        if fmt == "jsonl":
            import pyarrow.json as pjson

            return pjson.read_json(path)
        if fmt == "mcap":
            return _read_mcap(path, topic)
    except RejectError:
        raise
    except (pa.ArrowInvalid, OSError, ValueError, KeyError, EOFError) as exc:
        raise RejectError(STAGE, str(path), "", Reason.UNREADABLE, f"cannot read {fmt}: {exc}") from None
    except Exception as exc:  # noqa: BLE001 - the MCAP and CDR parsers raise anything on garbage bytes
        if fmt != "mcap":
            raise
        raise RejectError(STAGE, str(path), "", Reason.UNREADABLE,
                          f"cannot read mcap: {type(exc).__name__}: {exc}") from None
    raise RejectError(STAGE, str(path), "", Reason.UNREADABLE, f"unknown table format {fmt!r}")


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    elif hasattr(value, "__slots__") and not isinstance(value, (str, bytes)):
        for k in value.__slots__:
            _flatten(f"{prefix}.{k}" if prefix else k, getattr(value, k), out)
    elif isinstance(value, (int, float, bool, np.integer, np.floating)):
        out[prefix] = float(value)


def _read_mcap(path: Path, topic: str) -> pa.Table:
    """One topic of an MCAP file; JSON and ROS 2 (CDR) messages; the message log time is `time` (ns).

    Nested fields become dotted columns (``pose.position.x``).
    """
    try:
        make_reader = require_extra("mcap.reader", "mcap", "MCAP robot logs").make_reader
    except MissingExtraError as exc:  # each MCAP episode is a reject; the others go on
        raise RejectError(STAGE, str(path), "", Reason.UNREADABLE, str(exc)) from None
    decoders = []
    if importlib.util.find_spec("mcap_ros2") is not None:  # ROS 2 messages decode when it is installed
        from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

        decoders.append(Ros2DecoderFactory())
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=decoders)
        summary = reader.get_summary()
        topics = sorted({ch.topic for ch in summary.channels.values()}) if summary else []
        if not topic:
            if len(topics) != 1:
                raise RejectError(
                    STAGE, str(path), "", Reason.MISSING_COLUMN,
                    f"MCAP holds topics {topics}; name one with robot_log.mcap_topic "
                    "(or the manifest's robot_log.topic)",
                )
            topic = topics[0]
        elif topics and topic not in topics:
            raise RejectError(STAGE, str(path), "", Reason.MISSING_COLUMN,
                              f"topic {topic!r} not in MCAP (has {topics})")
        rows: list[dict[str, Any]] = []
        times: list[int] = []
        for schema, channel, message in reader.iter_messages(topics=[topic]):
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
            elif channel.message_encoding == "cdr":
                decoded = next(d for d in decoders).decoder_for("cdr", schema)(message.data)
            else:
                raise RejectError(STAGE, str(path), f"message {len(rows)}", Reason.UNREADABLE,
                                  f"unsupported message encoding {channel.message_encoding!r}")
            flat: dict[str, Any] = {}
            _flatten("", decoded, flat)
            rows.append(flat)
            times.append(message.log_time)
    keys = sorted({k for r in rows for k in r})
    cols = {"time": pa.array(times, pa.int64())}
    for k in keys:
        if k != "time":
            cols[k] = pa.array([r.get(k, np.nan) for r in rows], pa.float64())
    return pa.table(cols)


def column(table: pa.Table, name: str, path: Path) -> np.ndarray:
    if name not in table.column_names:
        raise RejectError(STAGE, str(path), "", Reason.MISSING_COLUMN,
                          f"required column {name!r} missing (has {table.column_names})")
    col = table.column(name)
    if pa.types.is_integer(col.type):
        return col.to_numpy(zero_copy_only=False).astype(np.int64, copy=False)
    if pa.types.is_floating(col.type) or pa.types.is_boolean(col.type):
        return col.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
    if pa.types.is_timestamp(col.type):
        return col.cast(pa.timestamp("ns")).cast(pa.int64()).to_numpy(zero_copy_only=False)
    raise RejectError(STAGE, str(path), "", Reason.MISSING_COLUMN, f"column {name!r} is {col.type}, not numeric")


AUTO_FACTOR = 4.0  # `auto` picks the unit whose rate lies within this factor of the expected rate
DECLARED_FACTOR = 30.0  # a declared unit whose rate lies farther off is wrong (units differ by 1000x)
SPAN_FACTOR = 100.0  # a stream spanning this many times what its rows take at the expected rate: a clock jump


def _rates(raw: np.ndarray) -> dict[str, float] | None:
    """The rate each unit implies for these times (from the median positive step), None without two times."""
    diffs = np.diff(raw.astype(np.float64))
    diffs = diffs[diffs > 0]
    if diffs.size == 0:
        return None
    step = float(np.median(diffs))
    return {u: 1.0 / (step * scale) for u, scale in TIME_UNITS.items()}


def resolve_time_unit(raw: np.ndarray, unit: str, expected_hz: float, path: Path, what: str) -> str:
    """The unit of a time column: for `auto` the one giving a rate within 4x of `expected_hz`; a declared
    unit must give a rate within 30x of it (ms declared for ns times is a reject, not a `no_overlap`)."""
    rates = _rates(raw)
    if rates is None:
        if unit != "auto":
            return unit
        raise RejectError(STAGE, str(path), what, Reason.IMPLAUSIBLE_TIME_UNIT,
                          "cannot infer the time unit from fewer than two increasing times")
    fits = [u for u, r in rates.items() if expected_hz / AUTO_FACTOR <= r <= expected_hz * AUTO_FACTOR]
    if unit != "auto":
        if expected_hz / DECLARED_FACTOR <= rates[unit] <= expected_hz * DECLARED_FACTOR:
            return unit
        hint = f"; the times look like {fits[0]} ({rates[fits[0]]:.3g} Hz)" if len(fits) == 1 else ""
        raise RejectError(
            STAGE, str(path), what, Reason.IMPLAUSIBLE_TIME_UNIT,
            f"declared time unit {unit!r} gives a rate of {rates[unit]:.3g} Hz, "
            f"expected about {expected_hz:g} Hz{hint}",
        )
    if len(fits) != 1:
        shown = ", ".join(f"{u}: {r:.3g} Hz" for u, r in rates.items())
        raise RejectError(
            STAGE, str(path), what, Reason.IMPLAUSIBLE_TIME_UNIT,
            f"no time unit gives a rate near the expected {expected_hz:g} Hz ({shown}); declare time_unit",
        )
    return fits[0]


def to_ns(raw: np.ndarray, unit: str, path: Path | None = None, what: str = "") -> np.ndarray:
    """Times in `unit` as int64 ns; values that do not fit int64 ns are an `implausible_time_unit` reject."""
    scale = TIME_UNITS[unit] * NS_PER_S
    if raw.size and float(np.max(np.abs(raw.astype(np.float64)))) * scale >= 2.0**63:
        raise RejectError(STAGE, str(path or ""), what, Reason.IMPLAUSIBLE_TIME_UNIT,
                          f"times in {unit!r} overflow int64 nanoseconds (largest {np.max(np.abs(raw)):.4g})")
    if unit == "ns" and raw.dtype.kind in "iu":
        return raw.astype(np.int64)
    if raw.dtype.kind in "iu" and float(scale).is_integer():
        return raw.astype(np.int64) * int(scale)
    return np.rint(raw.astype(np.float64) * scale).astype(np.int64)


def check_span(t: np.ndarray, expected_hz: float, path: Path, what: str) -> None:
    """Sorted times whose span is far beyond what their rows take at the expected rate hold a clock jump:
    a reject before anything sized by the span (the tick grid) is allocated."""
    if t.size < 2:
        return
    span_s = (int(t[-1]) - int(t[0])) / NS_PER_S
    nominal_s = max(t.size / expected_hz, 1.0)
    if span_s > SPAN_FACTOR * nominal_s:
        i = int(np.argmax(np.diff(t)))
        jump_s = (int(t[i + 1]) - int(t[i])) / NS_PER_S
        raise RejectError(
            STAGE, str(path), f"{what} row {i + 1}", Reason.IMPLAUSIBLE_SPAN,
            f"times span {_duration(span_s)} for {t.size} rows at about {expected_hz:g} Hz "
            f"({_duration(t.size / expected_hz)}); "
            f"the largest jump is {_duration(jump_s)} after row {i}",
        )


def _duration(seconds: float) -> str:
    for unit, size in (("days", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= size:
            return f"{seconds / size:.1f} {unit}"
    return f"{seconds:.3g} s"


def check_times(t: np.ndarray, path: Path, what: str) -> None:
    """Strictly increasing times, or a reject that names the first bad record."""
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        reason = Reason.DUPLICATE_TIME if d[bad[0]] == 0 else Reason.NON_MONOTONIC_TIME
        raise RejectError(
            STAGE, str(path), f"{what} row {i}", reason,
            f"time {t[i]} follows {t[i - 1]} ({int(bad.size)} such rows); times must strictly increase",
        )


def increasing_rows(t: np.ndarray) -> np.ndarray:
    """Indices of a longest strictly increasing subsequence of `t`: the fewest rows to drop so that
    the rest is in time order (one swapped pair loses one row, one row jumped ahead loses only it, a
    repeated row loses its later copy). Patience sorting, run backwards over the negated times so that
    among equal times the first one is kept."""
    if t.size < 2 or np.all(np.diff(t) > 0):
        return np.arange(t.size)
    import bisect

    values = (-t[::-1]).tolist()
    tails: list[int] = []  # tails[k]: smallest last value of an increasing run of length k + 1
    tail_at: list[int] = []
    prev = np.full(t.size, -1, np.int64)
    for i, v in enumerate(values):
        k = bisect.bisect_left(tails, v)
        if k == len(tails):
            tails.append(v)
            tail_at.append(i)
        else:
            tails[k], tail_at[k] = v, i
        prev[i] = tail_at[k - 1] if k else -1
    chain = []
    i = tail_at[-1]
    while i >= 0:
        chain.append(t.size - 1 - i)
        i = int(prev[i])
    return np.asarray(chain, np.int64)
