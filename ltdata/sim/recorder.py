"""What the two simulated collectors share while they record an episode (play: `collect.py`, oracle
demonstrations: `oracle_collect.py`): the host time of every physics substep, the robot log, the
camera as a real one behaves (a frame every 1/fps, a share dropped, received `latency_s` plus
zero-mean jitter after capture and never before the frame before it), the ground truth of every
substep (`truth.npz`) and the native label file. Which substeps are logged, and what drives the
arm, is each collector's own."""

from __future__ import annotations

import time
from typing import Any, Protocol

import numpy as np
import pyarrow as pa

from ..schema import SIM_RGB
from ..sources.raw import RawEpisodeWriter
from . import constants as C
from .env import LanguageTableEnv
from .state import SimState

CAMERA = SIM_RGB  # the camera's name: the simulator's observation key
LABEL_COLUMNS = ("episode_id", "start_frame", "end_frame", "instruction", "annotator", "label_id")
TRUTH_ARRAYS = "truth.npz"  # beside the episode's manifest, where ingest never looks


class RecorderSettings(Protocol):
    """How an episode is recorded (`collect.CollectConfig` has these fields)."""

    width: int
    height: int
    fps: float
    crf: int
    latency_s: float
    jitter_s: float
    drop_rate: float


def rate_mask(n: int, rate_hz: float) -> np.ndarray:
    """Substeps nearest to each 1/rate_hz instant (at 100 Hz: 2 or 3 substeps apart)."""
    mask = np.zeros(n, bool)
    k = np.arange(int(n * C.TIME_STEP * rate_hz) + 2)
    idx = np.rint(k / (rate_hz * C.TIME_STEP)).astype(np.int64)
    mask[idx[idx < n]] = True
    return mask


def joint_columns(env: LanguageTableEnv) -> dict[str, float]:
    """The arm's measured joint angles as robot-log columns `joint_1`, `joint_2`, ..."""
    return {f"joint_{j + 1}": float(q) for j, q in enumerate(env.joint_positions())}


class Camera:
    """The episode's primary camera. Which frames survive and each one's jitter are drawn from `rng`
    when it is made (a share `drop_rate` never arrives; the first frame always does)."""

    def __init__(self, writer: RawEpisodeWriter, rec: RecorderSettings, substep_ns: np.ndarray,
                 rng: np.random.Generator):
        self.track = writer.add_camera(CAMERA, rec.width, rec.height, rec.fps, primary=True, crf=rec.crf)
        self.every = int(round(1.0 / (rec.fps * C.TIME_STEP)))  # substeps per frame
        frames = np.arange(0, substep_ns.size, self.every).size
        self.keep = rng.random(frames) >= rec.drop_rate
        self.keep[0] = True
        self.jitter_ns = np.rint(rng.normal(0.0, rec.jitter_s * 1e9, frames)).astype(np.int64)
        self.latency_ns = int(round(rec.latency_s * 1e9))
        self.size = (rec.height, rec.width)
        self.substep_ns = substep_ns
        self.captured: list[int] = []  # substep of every frame written
        self.received: list[int] = []
        self.render_s = 0.0  # wall time spent rendering

    def capture(self, env: LanguageTableEnv, s: int) -> None:
        """Render and write the frame of substep `s`, if one is captured there and not dropped."""
        frame, rem = divmod(s, self.every)
        if rem or not self.keep[frame]:
            return
        t0 = time.perf_counter()
        rgb = env.render_rgb(self.size)
        self.render_s += time.perf_counter() - t0
        receive = int(self.substep_ns[s]) + self.latency_ns + int(self.jitter_ns[frame])
        if self.received:
            receive = max(receive, self.received[-1] + 1)
        self.track.add_frame(rgb, receive)
        self.captured.append(s)
        self.received.append(receive)


class Recording:
    """One episode being written: host times of its `substep_ns.size` substeps (at most), the robot
    log (`sample`: the substeps logged on every pass), the camera and the per-substep ground truth."""

    def __init__(self, writer: RawEpisodeWriter, rec: RecorderSettings, substep_ns: np.ndarray, sample: np.ndarray,
                 blocks: int, camera_rng: np.random.Generator):
        n = substep_ns.size
        self.writer = writer
        self.substep_ns = substep_ns
        self.sample = sample
        self.camera = Camera(writer, rec, substep_ns, camera_rng)
        self.block_xy, self.block_yaw = np.zeros((n, blocks, 2)), np.zeros((n, blocks))
        self.effector, self.target = np.zeros((n, 2)), np.zeros((n, 2))

    def log(self, s: int, state: SimState, columns: dict[str, float], after_ns: int = 0,
            target: np.ndarray | None = None) -> None:
        """A robot-log row for substep `s` (`after_ns` later on the host clock); `target`: the commanded
        target to log when it is not the one the arm executes (oracle collection with action noise)."""
        self.writer.add_robot_sample(int(self.substep_ns[s]) + after_ns, state.effector_xy,
                                     state.target_xy if target is None else target, **columns)

    def end_substep(self, env: LanguageTableEnv, s: int, state: SimState) -> None:
        """Keep substep `s`'s final state as ground truth and capture its camera frame."""
        self.block_xy[s], self.block_yaw[s] = state.block_xy, state.block_yaw
        self.effector[s], self.target[s] = state.effector_xy, state.target_xy
        self.camera.capture(env, s)

    def save_truth(self, latency_s: float, n: int) -> dict[str, Any]:
        """Write `truth.npz` of the first `n` substeps (those recorded) into the episode; its arrays."""
        arrays = self.truth_arrays(latency_s, n)
        np.savez_compressed(self.writer.tmp_dir / TRUTH_ARRAYS, **arrays)
        return arrays

    def truth_arrays(self, latency_s: float, n: int) -> dict[str, Any]:
        substep_ns = self.substep_ns[:n]
        capture_substep = np.asarray(self.camera.captured, np.int64)
        return {"latency_s": latency_s, "substep_ns": substep_ns, "block_xy": self.block_xy[:n],
                "block_yaw": self.block_yaw[:n], "effector": self.effector[:n], "target": self.target[:n],
                "capture_substep": capture_substep, "capture_ns": self.substep_ns[capture_substep],
                "receive_ns": np.asarray(self.camera.received, np.int64), "robot_ns": substep_ns[self.sample[:n]]}


def host_times(epoch_ns: int, n: int) -> np.ndarray:
    """Host-clock time of substeps 0..n-1 of an episode starting at `epoch_ns`."""
    return epoch_ns + np.rint(np.arange(n) * (C.TIME_STEP * 1e9)).astype(np.int64)


def label_table(rows: list[tuple[Any, ...]]) -> pa.Table:
    """Native label rows (`LABEL_COLUMNS`) as a table; frame numbers are integers, the rest strings."""
    columns = list(zip(*rows)) if rows else [()] * len(LABEL_COLUMNS)
    return pa.table({c: pa.array(list(v), pa.int64() if c.endswith("_frame") else pa.string())
                     for c, v in zip(LABEL_COLUMNS, columns)})


def csv_bytes(table: pa.Table) -> bytes:
    import pyarrow.csv as pcsv

    sink = pa.BufferOutputStream()
    pcsv.write_csv(table, sink)
    return sink.getvalue().to_pybytes()
