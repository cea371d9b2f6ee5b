"""The store tables of one synced episode (steps, frames, runs) and the consolidated tables' schemas.

Ingest builds them from the aligned ticks; ``ingest --from rlds`` builds the same tables from an
imported episode, so both write one layout (docs/store.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from .. import schema
from ..store import FRAME_SCHEMA
from ..sync.align import Aligned
from .ingest_read import CameraInput

EPISODE_TABLE_SCHEMA = pa.schema([
    ("episode_id", pa.string()), ("robot_id", pa.string()), ("operator", pa.string()), ("raw_dir", pa.string()),
    ("primary_camera", pa.string()), ("cameras", pa.list_(pa.string())), ("n_steps", pa.int64()),
    ("n_runs", pa.int64()),
    ("start_ns", pa.int64()), ("end_ns", pa.int64()), ("duration_s", pa.float64()), ("latency_s", pa.float64()),
    ("latency_method", pa.string()), ("fingerprint", pa.string()), ("metadata", pa.string()),
])
RUN_TABLE_SCHEMA = pa.schema([
    ("episode_id", pa.string()), ("run", pa.int64()), ("n_steps", pa.int64()), ("first_tick", pa.int64()),
    ("start_ns", pa.int64()), ("end_ns", pa.int64()),
])


def steps_table(episode_id: str, aligned: Aligned) -> pa.Table:
    n = aligned.n_steps

    def vec(a: np.ndarray) -> pa.Array:
        return pa.FixedSizeListArray.from_arrays(pa.array(a.astype(np.float64).ravel()), 2)

    cols: dict[str, pa.Array] = {
        "episode_id": pa.array([episode_id] * n, pa.string()),
        "run": pa.array(aligned.run, pa.int32()),
        "step": pa.array(aligned.step, pa.int32()),
        "tick": pa.array(aligned.tick, pa.int64()),
        "time_ns": pa.array(aligned.time_ns, pa.int64()),
        schema.EFFECTOR.store: vec(aligned.effector),
        schema.EFFECTOR_TARGET.store: vec(aligned.target),
        schema.ACTION.store: vec(aligned.action),
    }
    for name, values in aligned.extra.items():
        cols[f"extra.{name}"] = pa.array(values, pa.float64())
    for cam in aligned.frame_index:
        cols[schema.frame_index_col(cam)] = pa.array(aligned.frame_index[cam], pa.int64())
        cols[schema.capture_col(cam)] = pa.array(aligned.capture_ns[cam], pa.int64())
        cols[schema.offset_col(cam)] = pa.array(aligned.offset_ns[cam], pa.int64())
    return pa.table(cols)


def frame_table(cam: CameraInput, latency_ns: int) -> pa.Table:
    n = cam.video.n_frames
    return pa.Table.from_arrays(
        [
            pa.array(np.arange(n, dtype=np.int64)),
            pa.array(cam.video.pts),
            pa.array(cam.video.video_time_s()),
            pa.array(cam.clock.slots),
            pa.array(cam.receive_ns),
            pa.array(cam.clock.clock_ns),
            pa.array(cam.clock.clock_ns - latency_ns),
            pa.nulls(n, pa.int64()),
        ],
        schema=FRAME_SCHEMA,
    )


def run_rows(episode_id: str, aligned: Aligned) -> list[dict[str, Any]]:
    rows = []
    for r in range(aligned.n_runs):
        sel = np.flatnonzero(aligned.run == r)
        rows.append({"episode_id": episode_id, "run": r, "n_steps": int(sel.size),
                     "first_tick": int(aligned.tick[sel[0]]), "start_ns": int(aligned.time_ns[sel[0]]),
                     "end_ns": int(aligned.time_ns[sel[-1]])})
    return rows
