"""The publish stage's worker side: one store episode in, every output episode cut from it out.

A task reads the store episode's steps, decodes each camera once front to back (frames of
overlapping segments are decoded once and shared), resizes, and feeds every output episode's sink
(the format's worker side). Its result is kept in the work folder (JSON and Parquet: nothing read
back from disk is unpickled), so a killed publish resumes where it stopped.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import schema
from ..errors import RejectError
from ..executor import task_resources
from ..formats.base import EpisodeSink, Format
from ..formats.lerobot import image_hist
from ..formats.plan import Job, PlannedEpisode, PublishedEpisode
from ..frames import Resize, iter_frames
from ..schema import Reason, Reject, Stage
from ..store import Store, atomic_write_bytes, atomic_write_parquet

STAGE = Stage.PUBLISH
RESULT_FILE = "result.json"  # a finished store episode in the work folder; its vectors in VECTORS_FILE
VECTORS_FILE = "vectors.parquet"
RESULT_VERSION = 1
FLOAT32_MAX = float(np.finfo(np.float32).max)  # larger values would be published as inf


@dataclass(frozen=True)
class SourceTask:
    store_root: Path
    episode_id: str
    episodes: tuple[PlannedEpisode, ...]
    job: Job
    format: Format  # bound to the pipeline (it travels to the workers)
    work_dir: Path
    fingerprint: str


@dataclass
class SourceResult:
    episode_id: str
    episodes: list[PublishedEpisode]
    rejects: list[Reject]
    fingerprint: str
    resumed: bool = False
    frames_decoded: int = 0


@task_resources(num_cpus=1, memory_mb=2048)  # decode + resize + encode: the encoder's buffers (docs/scale.md)
def publish_source(task: SourceTask) -> SourceResult:
    """Decode one store episode once and produce every output episode cut from it (or rejects)."""
    prev = load_result(task.work_dir, task.fingerprint)
    if prev is not None:
        return prev
    if task.work_dir.exists():
        shutil.rmtree(task.work_dir)
    task.work_dir.mkdir(parents=True)
    try:
        result = _publish_source(task)
    except RejectError as exc:
        shutil.rmtree(task.work_dir, ignore_errors=True)
        return _rejected(task, exc.reject)
    save_result(task.work_dir, result)
    return result


def _rejected(task: SourceTask, why: Reject) -> SourceResult:
    """Every output episode of the task rejected for one reason."""
    rejects = [Reject(STAGE, why.file, f"{p.key} ({why.record})" if why.record else p.key, why.reason, why.message)
               for p in task.episodes]
    return SourceResult(task.episode_id, [], rejects, task.fingerprint)


def lost(task: SourceTask, why: str) -> SourceResult:
    """The executor's report of a task whose worker died or ran past its limit."""
    steps = str(Store(task.store_root).steps_path(task.episode_id))
    return _rejected(task, Reject(STAGE, steps, "", Reason.TIMEOUT.value, f"publishing store episode {why}"))


def save_result(work_dir: Path, result: SourceResult) -> None:
    """A finished store episode, for a resume: its vectors as float64 Parquet (exact), the rest as JSON.

    Never pickle: the work folder is read back, and unpickling a file runs whatever code it names.
    The JSON is written last, so it marks a complete result."""
    eps = result.episodes
    cols: dict[str, pa.Array] = {
        "episode": pa.array(np.repeat(np.arange(len(eps), dtype=np.int32), [e.length for e in eps]), pa.int32())}
    for name in sorted(eps[0].vectors) if eps else []:
        v = np.concatenate([e.vectors[name] for e in eps])
        cols[name] = pa.FixedSizeListArray.from_arrays(pa.array(v.ravel(), pa.float64()), v.shape[1])
    atomic_write_parquet(work_dir / VECTORS_FILE, pa.table(cols))
    doc = {"version": RESULT_VERSION, "episode_id": result.episode_id, "fingerprint": result.fingerprint,
           "frames_decoded": result.frames_decoded, "rejects": [r.to_dict() for r in result.rejects],
           "episodes": [{"planned": asdict(e.planned), "length": e.length, "artifacts": e.artifacts,
                         "sidecar": e.sidecar, "image_hists": {cam: h.tolist() for cam, h in e.image_hists.items()}}
                        for e in eps]}
    atomic_write_bytes(work_dir / RESULT_FILE, json.dumps(doc).encode())  # key order kept: the sidecar's columns


def load_result(work_dir: Path, fingerprint_: str) -> SourceResult | None:
    """The result `save_result` left, when it is complete, of this fingerprint, and its pieces still exist."""
    try:
        doc = json.loads((work_dir / RESULT_FILE).read_text())
        if not isinstance(doc, dict) or doc.get("version") != RESULT_VERSION or doc.get("fingerprint") != fingerprint_:
            return None
        table = pq.read_table(work_dir / VECTORS_FILE)
        vectors = {name: _vec(table, name) for name in table.column_names if name != "episode"}
        episodes, offset = [], 0
        for e in doc["episodes"]:
            n = int(e["length"])
            episodes.append(PublishedEpisode(
                PlannedEpisode(**e["planned"]), n, {k: v[offset:offset + n] for k, v in vectors.items()},
                {cam: np.asarray(h, np.int64) for cam, h in e["image_hists"].items()}, e["artifacts"], e["sidecar"]))
            offset += n
        if offset != table.num_rows:
            return None
        rejects = [Reject(**r) for r in doc["rejects"]]
    except (OSError, ValueError, KeyError, TypeError, pa.ArrowException):  # none, incomplete or foreign: redo the work
        return None
    if not all(Path(v["path"]).exists() for e in episodes for v in e.artifacts.get("pieces", {}).values()):
        return None
    return SourceResult(doc["episode_id"], episodes, rejects, fingerprint_, resumed=True,
                        frames_decoded=int(doc.get("frames_decoded", 0)))


def _vec(table: pa.Table, name: str) -> np.ndarray:
    col = table.column(name)
    if pa.types.is_fixed_size_list(col.type):
        flat = col.combine_chunks().flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), col.type.list_size).astype(np.float64)
    return col.to_numpy(zero_copy_only=False).astype(np.float64).reshape(-1, 1)


def _non_finite(vectors: dict[str, np.ndarray], sel: np.ndarray, p: PlannedEpisode) -> str | None:
    """Why an output episode's values cannot be published (NaN, inf, or beyond float32), else None."""
    for name, v in vectors.items():
        bad = ~(np.abs(v[sel]) <= FLOAT32_MAX)  # NaN compares False
        if bad.any():
            row, col = (int(x) for x in np.argwhere(bad)[0])
            return (f"{name}[{col}] = {float(v[sel][row, col])!r} at step {p.first_step + row} of run {p.run}: "
                    f"not a finite float32 (NaN, inf, or beyond {FLOAT32_MAX:.4g})")
    return None


def _publish_source(task: SourceTask) -> SourceResult:
    """Phases: select each output episode's steps, drop the non-finite ones, feed the frames, finish."""
    store = Store(task.store_root)
    steps = store.steps(task.episode_id)
    steps_file = str(store.steps_path(task.episode_id))
    rows = _rows(task, steps, steps_file)
    vectors = {f.store: _vec(steps, f.store) for f in schema.VECTOR_FEATURES}
    vectors.update({f"extra.{c}": _vec(steps, f"extra.{c}") for c in task.job.extras})
    rejects: list[Reject] = []
    kept = []
    for p, sel in zip(task.episodes, rows):
        why = _non_finite(vectors, sel, p)
        if why is None:
            kept.append((p, sel))
        else:  # never published: LeRobot would store inf, stats.json Infinity/NaN
            rejects.append(Reject(STAGE, steps_file, p.key, Reason.NON_FINITE.value, why))
    if not kept:
        return SourceResult(task.episode_id, [], rejects, task.fingerprint)
    episodes = tuple(p for p, _ in kept)
    rows = [sel for _, sel in kept]
    sinks = task.format.sinks(task.job, task.work_dir, episodes)
    hists, decoded = _feed(store, task, steps, steps_file, episodes, rows, sinks)
    out = []
    for ep, sink in zip(_published(store, task, steps, episodes, rows, vectors, hists), sinks):
        try:
            ep.artifacts = sink.finish(ep)
        except RejectError as exc:  # this output episode only (e.g. its instruction does not fit the format)
            r = exc.reject
            key = ep.planned.key
            rejects.append(Reject(STAGE, steps_file, f"{key} ({r.record})" if r.record else key, r.reason, r.message))
            continue
        out.append(ep)
    return SourceResult(task.episode_id, out, rejects, task.fingerprint, frames_decoded=decoded)


def _rows(task: SourceTask, steps: pa.Table, steps_file: str) -> list[np.ndarray]:
    """Each planned episode's rows of the steps table; the whole store episode is rejected when one
    of them is not in the store as planned, or a camera has no frame column."""
    run = steps.column("run").to_numpy().astype(np.int64)
    step = steps.column("step").to_numpy().astype(np.int64)
    rows: list[np.ndarray] = []
    for p in task.episodes:
        sel = np.flatnonzero((run == p.run) & (step >= p.first_step) & (step <= p.last_step))
        if sel.size != p.n_steps or not np.array_equal(step[sel], np.arange(p.first_step, p.last_step + 1)):
            raise RejectError(STAGE, steps_file, p.key, Reason.STORE_MISMATCH,
                              f"run {p.run} steps {p.first_step}..{p.last_step}: {sel.size} of {p.n_steps} "
                              "steps in the store")
        rows.append(sel)
    for cam in task.job.cameras:
        if schema.frame_index_col(cam) not in steps.column_names:
            raise RejectError(STAGE, steps_file, "", Reason.MISSING_COLUMN, f"no frames of camera {cam!r}")
    return rows


def _feed(store: Store, task: SourceTask, steps: pa.Table, steps_file: str, episodes: tuple[PlannedEpisode, ...],
          rows: list[np.ndarray], sinks: list[EpisodeSink]) -> tuple[list[dict[str, np.ndarray]], int]:
    """Decode each camera once, front to back, and hand every frame to the sinks of the episodes that
    show it; (per episode: per camera value counts, frames decoded). A failure aborts every sink."""
    job = task.job
    hists = [{cam: np.zeros((3, 256), np.int64) for cam in job.cameras} for _ in episodes]
    resize = Resize(job.width, job.height, job.interpolation)
    decoded = 0
    try:
        for cam in job.cameras:
            fi_all = steps.column(schema.frame_index_col(cam)).to_numpy()
            wants = [fi_all[sel] for sel in rows]
            for p, w in zip(episodes, wants):
                if np.any(np.diff(w) < 0) or np.any(w < 0):
                    raise RejectError(STAGE, steps_file, p.key, Reason.STORE_MISMATCH,
                                      f"camera {cam}: frame indices are not increasing")
            ptr = [0] * len(wants)
            frames_src = iter_frames(store.frame_source(task.episode_id, cam), store.frames(task.episode_id, cam),
                                     np.concatenate(wants) if wants else [], resize)
            for fi, rgb in frames_src:
                decoded += 1
                h = image_hist(rgb)
                for k, w in enumerate(wants):
                    while ptr[k] < w.size and w[ptr[k]] == fi:
                        sinks[k].add_frame(cam, rgb)
                        hists[k][cam] += h
                        ptr[k] += 1
    except BaseException:
        for s in sinks:
            s.abort()
        raise
    return hists, decoded


def _published(store: Store, task: SourceTask, steps: pa.Table, episodes: tuple[PlannedEpisode, ...],
               rows: list[np.ndarray], vectors: dict[str, np.ndarray],
               hists: list[dict[str, np.ndarray]]) -> list[PublishedEpisode]:
    """The output episodes with their values and sidecar row (artifacts come from the sinks)."""
    cameras = task.job.cameras
    meta = store.episode_meta(task.episode_id)
    latency = {cam: meta["cameras"][cam]["latency"]["latency_s"] for cam in cameras}
    time_ns = steps.column("time_ns").to_numpy()
    out = []
    for p, sel, hist in zip(episodes, rows, hists):
        side = {"key": p.key, "split": p.split, "source_episode_id": task.episode_id, "run": p.run,
                "first_step": p.first_step, "last_step": p.last_step, "task": p.task,
                "latency_s": json.dumps(latency, sort_keys=True),
                "time_ns": time_ns[sel].tolist(),
                "capture_ns": json.dumps({cam: steps.column(schema.capture_col(cam)).to_numpy()[sel].tolist()
                                          for cam in cameras}, sort_keys=True),
                "provenance": json.dumps(p.provenance, sort_keys=True),
                # simulated collection: seed, scene, task, outcome (the raw manifest's extra.sim), for `ltdata replay`
                "source_sim": json.dumps(meta.get("metadata", {}).get("extra", {}).get("sim"), sort_keys=True)}
        out.append(PublishedEpisode(p, int(sel.size), {k: v[sel] for k, v in vectors.items()}, hist, {}, side))
    return out
