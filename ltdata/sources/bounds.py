"""Physical plausibility of a loaded robot log, before any of it reaches the store.

Positions (measured effector and commanded target) are metres in the robot base frame, so they
must lie in the workspace target box (``ltdata/workspace.py``) plus ``inputs.position_margin_m``,
or in ``inputs.position_box_m``: a value of 1e39 or a log in millimetres is an ``out_of_bounds``
reject, not data (actions are differences of targets, so they are bounded too). An extra column
holding NaN/inf is not carried (one ``non_finite`` record names it), so no NaN reaches a dataset.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..config import InputsConfig
from ..errors import RejectError
from ..schema import Reason, Reject, Stage
from ..workspace import TARGET_X, TARGET_Y
from .robot_log import RobotLog

STAGE = Stage.INGEST


def position_box(cfg: InputsConfig) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) in metres that positions must lie in, margin included."""
    x0, x1, y0, y1 = cfg.position_box_m or (*TARGET_X, *TARGET_Y)
    m = cfg.position_margin_m
    return x0 - m, x1 + m, y0 - m, y1 + m


def check_robot_log(log: RobotLog, cfg: InputsConfig) -> RobotLog:
    """`log` with positions checked against `position_box` and non-finite extra columns left out."""
    x0, x1, y0, y1 = position_box(cfg)
    for what, values in (("effector", log.effector), ("target", log.target)):
        for axis, (lo, hi) in enumerate(((x0, x1), (y0, y1))):
            v = values[:, axis]
            bad = np.flatnonzero(~((v >= lo) & (v <= hi)))
            if bad.size:
                i = int(bad[0])
                raise RejectError(
                    STAGE, str(log.path), f"t={int(log.time_ns[i])} ns", Reason.OUT_OF_BOUNDS,
                    f"{what}_{'xy'[axis]} = {v[i]:.6g} is outside [{lo:g}, {hi:g}] m ({bad.size} of {v.size} rows); "
                    "positions are metres in the robot base frame (inputs.position_box_m, inputs.position_margin_m)",
                )
    extra = {}
    rejects = list(log.rejects)
    for name, values in log.extra.items():
        bad = ~np.isfinite(values)
        if bad.any():
            rejects.append(Reject(STAGE, str(log.path), f"column {name}", Reason.NON_FINITE.value,
                                  f"{int(bad.sum())} of {values.size} values are NaN/inf; column not carried"))
        else:
            extra[name] = values
    return dataclasses.replace(log, extra=extra, rejects=rejects)
