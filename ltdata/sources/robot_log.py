"""The robot log: host times plus measured and commanded effector xy, other numeric columns kept."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import RobotLogConfig
from ..errors import RejectError
from ..schema import ROBOT_REQUIRED, ROBOT_TIME, Reason, Reject
from .raw import RobotLogSpec
from .tables import STAGE, check_span, column, increasing_rows, read_table, resolve_time_unit, to_ns


@dataclass
class RobotLog:
    path: Path
    time_ns: np.ndarray  # int64, strictly increasing
    effector: np.ndarray  # (n, 2) measured xy
    target: np.ndarray  # (n, 2) commanded xy
    extra: dict[str, np.ndarray]  # other numeric columns, by their raw name
    unit: str  # the time unit that was used
    rejects: list[Reject] = field(default_factory=list)  # rows dropped (non-finite values)


def load_robot_log(spec: RobotLogSpec, cfg: RobotLogConfig, manifest_unit: str | None) -> RobotLog:
    topic = spec.topic or cfg.mcap_topic
    table = read_table(spec.path, spec.format, topic=topic)
    names = {c: cfg.columns.get(c, c) for c in (ROBOT_TIME, *ROBOT_REQUIRED)}
    missing = [raw for raw in names.values() if raw not in table.column_names]
    if missing:
        raise RejectError(
            STAGE, str(spec.path), "", Reason.MISSING_COLUMN,
            f"required column(s) {missing} missing (has {table.column_names}); map them in [robot_log.columns]",
        )
    if table.num_rows == 0:
        raise RejectError(STAGE, str(spec.path), "", Reason.TOO_SHORT, "robot log has no rows")
    raw_time = column(table, names[ROBOT_TIME], spec.path)
    required = np.stack([column(table, names[c], spec.path).astype(np.float64) for c in ROBOT_REQUIRED], axis=1)
    finite = np.isfinite(required).all(axis=1) & np.isfinite(raw_time.astype(np.float64))
    rejects = [
        Reject(STAGE, str(spec.path), f"row {i}", Reason.NON_FINITE.value,
               "NaN/inf in time or effector/target columns; row dropped")
        for i in np.flatnonzero(~finite)
    ]
    rows = np.flatnonzero(finite)  # file row of each kept row
    if rows.size < 2:
        raise RejectError(STAGE, str(spec.path), "", Reason.TOO_SHORT, f"robot log has {rows.size} usable row(s)")
    unit = resolve_time_unit(raw_time[rows], manifest_unit or cfg.time_unit, cfg.rate_hz, spec.path, names[ROBOT_TIME])
    t = to_ns(raw_time[rows], unit, spec.path, names[ROBOT_TIME])
    ordered = _ordered_rows(t, rows, cfg, spec.path, rejects)
    rows, t = rows[ordered], t[ordered]
    check_span(t, cfg.rate_hz, spec.path, "robot log")
    required = required[rows]
    used = set(names.values())
    extra = {}
    for name in table.column_names:
        if name in used:
            continue
        try:
            values = column(table, name, spec.path)
        except RejectError:
            continue  # non-numeric columns (e.g. strings) are not carried
        extra[name] = values.astype(np.float64)[rows]
    return RobotLog(spec.path, t, required[:, :2], required[:, 2:], extra, unit, rejects)


def _ordered_rows(t: np.ndarray, rows: np.ndarray, cfg: RobotLogConfig, path: Path,
                  rejects: list[Reject]) -> np.ndarray:
    """Positions (into `t`) of the rows kept in time order; each dropped row is reported. More than
    `max_unordered_share` of the log out of order is no stray row but a broken clock: a reject."""
    keep = increasing_rows(t)
    if keep.size == t.size:
        return keep
    dropped = np.setdiff1d(np.arange(t.size), keep)
    repeats = np.isin(t[dropped], t[keep])  # same time as a kept row: a duplicate, else out of order
    share = dropped.size / t.size
    if share > cfg.max_unordered_share:
        raise RejectError(
            STAGE, str(path), f"robot log row {int(rows[dropped[0]])}",
            Reason.DUPLICATE_TIME if repeats.all() else Reason.NON_MONOTONIC_TIME,
            f"{dropped.size} of {t.size} rows ({share:.1%}) are out of time order, more than "
            f"robot_log.max_unordered_share = {cfg.max_unordered_share:g}; times must strictly increase",
        )
    for i, repeat in zip(dropped.tolist(), repeats.tolist()):
        reason = Reason.DUPLICATE_TIME if repeat else Reason.NON_MONOTONIC_TIME
        why = "repeats a kept row's time" if repeat else "is out of time order"
        rejects.append(Reject(STAGE, str(path), f"row {int(rows[i])}", reason.value,
                              f"time {int(t[i])} {why}; row dropped"))
    return keep
