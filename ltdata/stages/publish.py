"""`ltdata publish`: the store's synced steps (+ segments) -> a training dataset (LeRobot v3.0).

Plan: one output episode per labeled segment (layout ``segments``, task = the cleaned
instruction) or per synced run (layout ``collect``, task = ``schema.LEROBOT_COLLECT_TASK``, the
run's labeled segments recorded in the sidecar). Splits go by collect episode: a stable hash of
the store episode id against ``validation_share``, so overlapping segments never straddle the
split and appending never moves an episode. Train episodes come first.

Work: one task per store episode (run by the executor): read its steps, decode each camera
once front to back (frames of overlapping segments are decoded once and shared), resize, and
feed every output episode's sink (LeRobot: encoded mp4 pieces, one per camera and lane of
episodes that do not overlap; RLDS: one serialized episode record, so the costly work runs in the
workers for both). The
parent consumes the results in plan order, so the output is the same for any ``--workers``.

Files: everything happens in ``.<out>.partial/`` beside the output; finished store episodes
are kept there (keyed by a fingerprint, as JSON and Parquet: nothing read back from disk is
unpickled), so a killed publish resumes where it stopped; the finished dataset is renamed into
place. One publish writes an output at a time: the lock ``.<out>.lock`` beside it is held from
the first check to the final rename. Episodes whose frames cannot be decoded, or whose values are
not finite float32 (``non_finite``), are rejected (store rejects, stage ``publish``); the rest is
published.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import schema
from ..config import Pipeline
from ..errors import InputError, LtdataError, OutputError, RejectError, StrictError
from ..executor import Executor, LocalExecutor
from ..formats import lerobot as lr
from ..formats import rlds as rlds_format
from ..frames import Resize, iter_frames
from ..ids import check_id, id_problem, safe_child
from ..locks import exclusive_lock
from ..schema import Reason, Reject
from ..store import Store, atomic_write_bytes, atomic_write_parquet, fingerprint, new_tmp_dir, replace_dir

STAGE = "publish"
PARTIAL_SUFFIX = ".partial"
RESULT_FILE = "result.json"  # a finished store episode in the work folder; its vectors in VECTORS_FILE
VECTORS_FILE = "vectors.parquet"
RESULT_VERSION = 1
FLOAT32_MAX = float(np.finfo(np.float32).max)  # larger values would be published as inf
# Write failures of the output's file system (full, quota, read-only, file too large, I/O): one clear error.
WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG, errno.EIO)


# ---------------------------------------------------------------------------- the plan


@dataclass(frozen=True)
class PlannedEpisode:
    """One output episode: steps first..last (inclusive) of one run of one store episode."""

    key: str  # stable identity (segment id, or "<episode>:run<r>")
    source: str  # store episode id
    run: int
    first_step: int
    last_step: int
    task: str
    split: str
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return self.last_step - self.first_step + 1


def split_of(episode_id: str, validation_share: float) -> str:
    """Stable split of a collect episode: blake2b(id) as a fraction of 2**64 against the share."""
    h = int.from_bytes(hashlib.blake2b(episode_id.encode(), digest_size=8).digest(), "big") / 2**64
    return "validation" if h < validation_share else "train"


def plan_episodes(store: Store, layout: str, validation_share: float) -> tuple[list[PlannedEpisode], list[Reject]]:
    """Output episodes in dataset order (train first, then by source, run, steps) + rejects."""
    runs = {(r["episode_id"], r["run"]): r["n_steps"] for r in store.runs().to_pylist()}
    segments = store.segments()
    rejects: list[Reject] = []
    planned: list[PlannedEpisode] = []
    seg_file = str(store.root / "segments.parquet")
    if layout == "segments":
        if segments is None:
            raise InputError(f"{store.root}: no segments.parquet; run `ltdata relabel-join` first, "
                              "or publish whole runs with --layout collect")
        for s in segments.to_pylist():
            where = s["segment_id"]
            n_run = runs.get((s["episode_id"], s["run"]))
            if n_run is None:
                rejects.append(Reject(STAGE, seg_file, where, Reason.STORE_MISMATCH.value,
                                      f"episode {s['episode_id']!r} run {s['run']} is not in the store"))
                continue
            if not 0 <= s["first_step"] <= s["last_step"] < n_run:
                rejects.append(Reject(STAGE, seg_file, where, Reason.STORE_MISMATCH.value,
                                      f"steps {s['first_step']}..{s['last_step']} outside run {s['run']} "
                                      f"of {s['episode_id']!r} (0..{n_run - 1})"))
                continue
            if not (s["instruction"] or "").strip():
                rejects.append(Reject(STAGE, seg_file, where, Reason.EMPTY_TEXT.value, "instruction is empty"))
                continue
            prov = {"segment_id": s["segment_id"], "instruction_raw": s["instruction_raw"], "label_id": s["label_id"],
                    "annotator": s["annotator"], "label_file": s["source_file"], "label_row": s["source_row"]}
            planned.append(PlannedEpisode(s["segment_id"], s["episode_id"], s["run"], s["first_step"], s["last_step"],
                                          s["instruction"], split_of(s["episode_id"], validation_share), prov))
    elif layout == "collect":
        by_run: dict[tuple[str, int], list[dict[str, Any]]] = {}
        for s in segments.to_pylist() if segments is not None else []:
            by_run.setdefault((s["episode_id"], s["run"]), []).append(
                {"segment_id": s["segment_id"], "first_frame": s["first_step"], "last_frame": s["last_step"],
                 "instruction": s["instruction"]})
        for (eid, run), n in runs.items():
            labeled = sorted(by_run.get((eid, run), []), key=lambda d: (d["first_frame"], d["last_frame"], d["segment_id"]))
            planned.append(PlannedEpisode(f"{eid}:run{run}", eid, run, 0, n - 1, schema.LEROBOT_COLLECT_TASK,
                                          split_of(eid, validation_share), {"segments": labeled}))
    else:
        raise LtdataError(f"unknown layout {layout!r}; choose segments or collect")
    planned.sort(key=lambda p: (p.split != "train", p.source, p.run, p.first_step, p.last_step, p.key))
    return planned, rejects


# ---------------------------------------------------------------------------- formats


class EpisodeSink(Protocol):
    """Worker side of a format: takes one output episode's frames, camera by camera, in order."""

    def add_frame(self, camera: str, rgb: np.ndarray) -> None: ...

    def finish(self, episode: PublishedEpisode) -> dict[str, Any]:
        """Close and return JSON-able artifacts for the writer; files it made are listed under
        "pieces" as {name: {"path": ...}} (a resume checks they still exist). `episode`
        holds everything but the artifacts, for formats that serialize whole episodes in the worker."""

    def abort(self) -> None: ...


@dataclass
class PublishedEpisode:
    """A finished output episode as the parent hands it to a format writer (store names)."""

    planned: PlannedEpisode
    length: int
    vectors: dict[str, np.ndarray]  # store column -> (length, d) float64
    image_hists: dict[str, np.ndarray]  # camera -> (3, 256) value counts
    artifacts: dict[str, Any]
    sidecar: dict[str, Any]


@dataclass(frozen=True)
class Job:
    """What every worker and writer needs to know about the dataset being published."""

    fps: int
    robot_type: str
    cameras: tuple[str, ...]
    extras: tuple[str, ...]  # extra robot columns (store names without "extra.")
    width: int
    height: int
    interpolation: str
    codec: lr.VideoCodec
    chunks_size: int
    data_files_size_in_mb: float
    video_files_size_in_mb: float


class DatasetFormat(Protocol):
    """A publish target. `--format NAME` picks one from FORMATS."""

    name: str

    def sinks(self, job: Job, work_dir: Path, episodes: tuple[PlannedEpisode, ...]) -> list[EpisodeSink]:
        """One sink per episode of a store episode (in plan order), made together so that a format
        may share work between them."""

    def is_dataset(self, path: Path) -> bool: ...

    def published_keys(self, path: Path) -> set[str]:
        """Keys of the episodes an existing dataset already holds (for --append)."""

    def write(self, root: Path, job: Job, episodes: Iterator[PublishedEpisode], info: dict[str, Any],
              append_from: Path | None) -> dict[str, Any]:
        """Write the whole dataset into `root` (a temporary folder); returns summary counts."""


def lanes(episodes: tuple[PlannedEpisode, ...]) -> list[int]:
    """Lane of each episode (plan order): episodes in one lane do not share a step, so their frames
    arrive one episode after the other and one encoder per lane and camera can take them all."""
    ends: list[tuple[int, int]] = []  # per lane: (run, last step) of its latest episode
    out = []
    for p in episodes:
        lane = next((i for i, end in enumerate(ends) if end < (p.run, p.first_step)), len(ends))
        if lane == len(ends):
            ends.append((p.run, p.last_step))
        else:
            ends[lane] = (p.run, p.last_step)
        out.append(lane)
    return out


class _Lane:
    """The open pieces (one per camera) of one lane, and where each of its episodes starts in them."""

    def __init__(self, job: Job, work_dir: Path, name: str):
        self.job, self.dir, self.name = job, work_dir, name
        self.pieces: dict[str, lr.VideoPiece] = {}
        self.starts: dict[tuple[str, str], int] = {}  # (episode key, camera) -> first frame in the piece

    def add_frame(self, key: str, camera: str, rgb: np.ndarray) -> None:
        piece = self.pieces.get(camera)
        if piece is None:
            path = self.dir / camera / f"{self.name}.mp4"
            piece = self.pieces[camera] = lr.VideoPiece(path, self.job.fps, self.job.width, self.job.height,
                                                        self.job.codec)
        if (key, camera) not in self.starts:  # the lane's episodes arrive one after the other
            self.starts[(key, camera)] = piece.start_episode()
        piece.add(rgb)

    def spans(self, key: str) -> dict[str, dict[str, Any]]:
        for piece in self.pieces.values():  # every frame is in by the time an episode finishes
            piece.close()
        return {cam: {"path": str(piece.path), "start": self.starts[(key, cam)]}
                for cam, piece in self.pieces.items() if (key, cam) in self.starts}

    def abort(self) -> None:
        for piece in self.pieces.values():
            try:
                piece.close()
            except Exception:  # the piece is deleted anyway
                pass
            piece.path.unlink(missing_ok=True)


class _LeRobotSink:
    def __init__(self, lane: _Lane, key: str):
        self.lane, self.key = lane, key

    def add_frame(self, camera: str, rgb: np.ndarray) -> None:
        self.lane.add_frame(self.key, camera, rgb)

    def finish(self, episode: PublishedEpisode) -> dict[str, Any]:
        return {"pieces": self.lane.spans(self.key)}

    def abort(self) -> None:
        self.lane.abort()


class LeRobotFormat:
    name = "lerobot"

    def sinks(self, job: Job, work_dir: Path, episodes: tuple[PlannedEpisode, ...]) -> list[EpisodeSink]:
        lane_of = lanes(episodes)
        shared = [_Lane(job, work_dir, f"lane{i:03d}") for i in range(max(lane_of, default=-1) + 1)]
        return [_LeRobotSink(shared[i], p.key) for i, p in zip(lane_of, episodes)]

    def is_dataset(self, path: Path) -> bool:
        return lr.is_lerobot_dataset(path)

    def published_keys(self, path: Path) -> set[str]:
        side = lr.read_sidecar(path)
        if side is None:
            raise LtdataError(f"{path}: has no ltdata sidecar ({lr.SIDECAR_DIR}); --append only extends datasets ltdata wrote")
        return set(side.column("key").to_pylist())

    def spec(self, job: Job) -> lr.DatasetSpec:
        feats: dict[str, dict[str, Any]] = {}
        for cam in job.cameras:
            feats[schema.lerobot_image_key(cam)] = lr.video_feature(job.height, job.width, job.fps, job.codec)
        for f in schema.VECTOR_FEATURES:
            feats[f.lerobot] = lr.vector_feature(f.names)
        for col in job.extras:
            feats[schema.lerobot_extra_key(col)] = {"dtype": "float32", "shape": [1], "names": None}
        return lr.DatasetSpec(job.fps, job.robot_type, feats, tuple(schema.lerobot_image_key(c) for c in job.cameras),
                              job.codec, job.chunks_size, job.data_files_size_in_mb, job.video_files_size_in_mb)

    def write(self, root: Path, job: Job, episodes: Iterator[PublishedEpisode], info: dict[str, Any],
              append_from: Path | None) -> dict[str, Any]:
        spec = self.spec(job)
        existing = old_side = None
        splits: dict[str, list[int]] = {"train": [], "validation": []}
        if append_from is not None:
            old_spec = lr.spec_from_info(lr.read_info(append_from))
            if old_spec.features != spec.features or old_spec.fps != spec.fps:
                raise LtdataError(f"{append_from}: its features/fps differ from this publish; cannot --append "
                                  "(publish to a new folder, or use the same settings)")
            _link_copy(append_from, root)
            existing = lr.existing_state(root)
            old_side = lr.read_sidecar(root)
            for i, s in enumerate(old_side.column("split").to_pylist()):
                splits[s].append(i)
        writer = lr.DatasetWriter(root, spec, existing)
        try:
            for ep in episodes:
                cols = {f.lerobot: ep.vectors[f.store] for f in schema.VECTOR_FEATURES}
                cols.update({schema.lerobot_extra_key(c): ep.vectors[f"extra.{c}"] for c in job.extras})
                videos = {schema.lerobot_image_key(c): lr.VideoSpan(Path(v["path"]), v["start"])
                          for c, v in ep.artifacts["pieces"].items()}
                hists = {schema.lerobot_image_key(c): h for c, h in ep.image_hists.items()}
                index = writer.add(lr.EpisodeData(ep.planned.task, ep.length, cols, videos, hists, ep.sidecar))
                splits[ep.planned.split].append(index)
            writer.close()
        except BaseException:
            writer.abort()
            raise
        if writer.ep_index == (existing.episodes if existing else 0):
            return {"episodes": 0, "frames": 0, "tasks": 0, "splits": {}}  # every episode was rejected
        lr.write_tasks(root, writer.tasks)
        split_ranges = {k: _ranges(v) for k, v in splits.items() if v}
        lr.write_info(root, spec, writer.ep_index, writer.frame_index, len(writer.tasks), split_ranges)
        lr.write_sidecar(root, writer.sidecar_rows, {**info, "splits": {k: v for k, v in splits.items() if v}}, old_side)
        lr.write_stats(root, lr.aggregate_stats(root, spec))
        return {"episodes": writer.ep_index, "frames": writer.frame_index, "tasks": len(writer.tasks),
                "splits": {k: len(v) for k, v in splits.items()}}


FORMATS: dict[str, DatasetFormat] = {"lerobot": LeRobotFormat()}
FORMATS["rlds"] = rlds_format.RldsFormat()  # RLDS/TFDS (ltdata/formats/rlds.py); bound to pipeline.rlds below


def _ranges(indices: list[int]) -> str:
    """[0,1,2,5,6] -> "0:3,5:7" (LeRobot's "start:stop" split notation, comma-joined when broken)."""
    out, start, prev = [], None, None
    for i in sorted(indices):
        if start is None:
            start = prev = i
        elif i == prev + 1:
            prev = i
        else:
            out.append(f"{start}:{prev + 1}")
            start = prev = i
    if start is not None:
        out.append(f"{start}:{prev + 1}")
    return ",".join(out)


def _link_copy(src: Path, dst: Path) -> None:
    """Copy a dataset for appending: data and videos hard-linked (never rewritten), meta copied."""
    for path in sorted(src.rglob("*")):
        if not path.is_file():
            continue
        rel = path.relative_to(src)
        target = dst / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        if rel.parts[0] in ("data", "videos"):
            try:
                os.link(path, target)
                continue
            except OSError:
                pass
        shutil.copy2(path, target)


# ---------------------------------------------------------------------------- one store episode (worker)


@dataclass(frozen=True)
class SourceTask:
    store_root: Path
    episode_id: str
    episodes: tuple[PlannedEpisode, ...]
    job: Job
    format: DatasetFormat  # bound to the pipeline (it travels to the workers)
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


def _lost(task: SourceTask, why: str) -> SourceResult:
    """The executor's report of a task whose worker died or ran past its limit."""
    steps = str(Store(task.store_root).steps_path(task.episode_id))
    return _rejected(task, Reject(STAGE, steps, "", Reason.TIMEOUT.value, f"publishing store episode {why}"))


# ---------------------------------------------------------------------------- finished store episodes on disk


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
    store = Store(task.store_root)
    job = task.job
    eid = task.episode_id
    steps = store.steps(eid)
    steps_file = str(store.steps_path(eid))
    run = steps.column("run").to_numpy().astype(np.int64)
    step = steps.column("step").to_numpy().astype(np.int64)
    time_ns = steps.column("time_ns").to_numpy()
    meta = store.episode_meta(eid)
    rows: list[np.ndarray] = []
    for p in task.episodes:
        sel = np.flatnonzero((run == p.run) & (step >= p.first_step) & (step <= p.last_step))
        if sel.size != p.n_steps or not np.array_equal(step[sel], np.arange(p.first_step, p.last_step + 1)):
            raise RejectError(STAGE, steps_file, p.key, Reason.STORE_MISMATCH,
                              f"run {p.run} steps {p.first_step}..{p.last_step}: {sel.size} of {p.n_steps} steps in the store")
        rows.append(sel)
    for cam in job.cameras:
        if schema.frame_index_col(cam) not in steps.column_names:
            raise RejectError(STAGE, steps_file, "", Reason.MISSING_COLUMN, f"no frames of camera {cam!r}")
    vectors_all = {f.store: _vec(steps, f.store) for f in schema.VECTOR_FEATURES}
    vectors_all.update({f"extra.{c}": _vec(steps, f"extra.{c}") for c in job.extras})
    rejects: list[Reject] = []
    kept = []
    for p, sel in zip(task.episodes, rows):
        why = _non_finite(vectors_all, sel, p)
        if why is None:
            kept.append((p, sel))
        else:  # never published: LeRobot would store inf, stats.json Infinity/NaN
            rejects.append(Reject(STAGE, steps_file, p.key, Reason.NON_FINITE.value, why))
    if not kept:
        return SourceResult(eid, [], rejects, task.fingerprint)
    episodes = tuple(p for p, _ in kept)
    rows = [sel for _, sel in kept]
    sinks = task.format.sinks(job, task.work_dir, episodes)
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
            frames_src = iter_frames(store.frame_source(eid, cam), store.frames(eid, cam),
                                     np.concatenate(wants) if wants else [], resize)
            for fi, rgb in frames_src:
                decoded += 1
                h = lr.image_hist(rgb)
                for k, w in enumerate(wants):
                    while ptr[k] < w.size and w[ptr[k]] == fi:
                        sinks[k].add_frame(cam, rgb)
                        hists[k][cam] += h
                        ptr[k] += 1
    except BaseException:
        for s in sinks:
            s.abort()
        raise
    out = []
    latency = {cam: meta["cameras"][cam]["latency"]["latency_s"] for cam in job.cameras}
    for p, sel, sink, hist in zip(episodes, rows, sinks, hists):
        side = {"key": p.key, "split": p.split, "source_episode_id": eid, "run": p.run,
                "first_step": p.first_step, "last_step": p.last_step, "task": p.task,
                "latency_s": json.dumps(latency, sort_keys=True),
                "time_ns": time_ns[sel].tolist(),
                "capture_ns": json.dumps({cam: steps.column(schema.capture_col(cam)).to_numpy()[sel].tolist()
                                          for cam in job.cameras}, sort_keys=True),
                "provenance": json.dumps(p.provenance, sort_keys=True)}
        ep = PublishedEpisode(p, int(sel.size), {k: v[sel] for k, v in vectors_all.items()}, hist, {}, side)
        try:
            ep.artifacts = sink.finish(ep)
        except RejectError as exc:  # this output episode only (e.g. its instruction does not fit the format)
            r = exc.reject
            rejects.append(Reject(STAGE, steps_file, f"{p.key} ({r.record})" if r.record else p.key, r.reason, r.message))
            continue
        out.append(ep)
    return SourceResult(eid, out, rejects, task.fingerprint, frames_decoded=decoded)


# ---------------------------------------------------------------------------- the stage


@dataclass
class PublishReport:
    out: Path
    format: str
    layout: str
    episodes: int
    frames: int
    tasks: int
    splits: dict[str, int]
    new_episodes: int
    resumed_sources: int
    up_to_date: bool
    rejects: list[Reject]

    def summary(self) -> dict[str, Any]:
        d = asdict(self)
        d["out"] = str(self.out)
        d["rejects"] = len(self.rejects)
        return d


def _job(store: Store, pipeline: Pipeline, sources: list[str]) -> Job:
    rate = store.info().control_rate_hz
    if float(rate) != int(rate):
        raise LtdataError(f"{store.root}: control rate {rate} Hz is not an integer; LeRobot datasets need an integer "
                          "fps (re-ingest with an integer --control-rate)")
    eps = {r["episode_id"]: r for r in store.episodes().to_pylist()}
    cameras = tuple(eps[sources[0]]["cameras"]) if sources else ()
    for cam in cameras:  # camera names become video folders and file names
        try:
            check_id(cam, "camera name")
        except LtdataError as exc:
            raise InputError(f"{store.root}: episode {sources[0]!r}: {exc}") from None
    extras: set[str] | None = None
    for eid in sources:
        cols = {c[len("extra."):] for c in pq.read_schema(store.steps_path(eid)).names if c.startswith("extra.")}
        extras = cols if extras is None else extras & cols
    cfg = pipeline.publish
    return Job(
        fps=int(rate), robot_type=pipeline.robot_type, cameras=cameras, extras=tuple(sorted(extras or ())),
        width=cfg.image_width or pipeline.output.image_width, height=cfg.image_height or pipeline.output.image_height,
        interpolation=cfg.interpolation,
        codec=lr.VideoCodec(cfg.codec, cfg.crf, cfg.g, cfg.preset, cfg.pix_fmt),
        chunks_size=cfg.chunks_size, data_files_size_in_mb=cfg.data_files_size_in_mb,
        video_files_size_in_mb=cfg.video_files_size_in_mb,
    )


def publish(
    store_dir: str | Path,
    out: str | Path,
    pipeline: Pipeline,
    *,
    fmt: str = "lerobot",
    append: bool = False,
    executor: Executor | None = None,
    strict: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> PublishReport:
    """Publish the store at `store_dir` as a dataset at `out` (see the module docstring).

    Holds the output's lock (``.<out>.lock`` beside it) from the first look at `out` to the final
    rename, so a second publish into the same `out` is refused (LockedError) instead of racing it."""
    store = Store.open(store_dir)
    out = Path(out).resolve()
    if fmt not in FORMATS:
        raise LtdataError(f"unknown format {fmt!r}; available: {', '.join(sorted(FORMATS))}")
    format_ = FORMATS[fmt]
    if hasattr(format_, "bind"):  # formats configured by their own pipeline section (rlds)
        format_ = format_.bind(pipeline, store)
    if not 0.0 <= pipeline.publish.validation_share < 1.0:
        raise LtdataError(f"publish.validation_share {pipeline.publish.validation_share} must be in [0, 1)")
    check_output_folder(out)
    with exclusive_lock(out, "dataset", beside=True):
        try:
            return _publish(store, out, pipeline, fmt, format_, append, executor or LocalExecutor(1), strict, progress)
        except OSError as exc:
            if exc.errno not in WRITE_ERRNOS:
                raise
            where = f" ({exc.filename})" if exc.filename else ""
            raise OutputError(f"{out}: cannot write the dataset: {os.strerror(exc.errno)}{where}; nothing was replaced "
                              "(the work so far is kept for a resume)") from None


def check_output_folder(out: Path) -> None:
    """`out` (a dataset folder to write) and its nearest existing ancestor must be folders, not files."""
    for path in (out, *out.parents):
        if path.exists():
            if not path.is_dir():
                raise OutputError(f"{path}: is a file, not a folder; --out names the dataset folder to write")
            return


def merge_datasets(sources: list[Path], out: str | Path) -> dict[str, Any]:
    """`ltdata merge`: LeRobot datasets merged (``lerobot.merge``) in a temporary folder beside `out`, then
    renamed into place, under `out`'s lock (the one publish takes). `out` must not exist or be empty."""
    if len(sources) < 2:
        raise LtdataError("merge needs at least two datasets")
    out = Path(out).resolve()
    check_output_folder(out)
    with exclusive_lock(out, "dataset", beside=True):
        if out.exists() and any(out.iterdir()):
            raise OutputError(f"{out}: exists and is not empty")
        tmp = new_tmp_dir(out.parent, out.name)
        try:
            summary = lr.merge([Path(p) for p in sources], tmp)
            replace_dir(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return summary


def _safe_sources(planned: list[PlannedEpisode], store: Store) -> tuple[list[PlannedEpisode], list[Reject]]:
    """Store episode ids become work-folder names: an id outside the id rule (an old store) is rejected."""
    keep, rejects = [], []
    for p in planned:
        problem = id_problem(p.source)
        if problem is None:
            keep.append(p)
        else:
            rejects.append(Reject(STAGE, str(store.root / "episodes.parquet"), p.key, Reason.INVALID_ID.value,
                                  f"store episode id {problem}"))
    return keep, rejects


def _publish(store: Store, out: Path, pipeline: Pipeline, fmt: str, format_: DatasetFormat, append: bool,
             executor: Executor, strict: bool, progress: Callable[[int, int], None] | None) -> PublishReport:
    settings = {"format_settings": format_.settings()} if hasattr(format_, "settings") else {}
    cfg = pipeline.publish
    planned, rejects = plan_episodes(store, cfg.layout, cfg.validation_share)
    planned, unsafe = _safe_sources(planned, store)
    rejects += unsafe
    store_eps = {r["episode_id"]: r for r in store.episodes().to_pylist()}
    if append:
        if not format_.is_dataset(out):
            raise LtdataError(f"{out}: --append needs an existing {fmt} dataset there")
        have = format_.published_keys(out)
        planned = [p for p in planned if p.key not in have]
    elif out.exists() and any(out.iterdir()) and not format_.is_dataset(out):
        raise LtdataError(f"{out}: exists and is not a {fmt} dataset; refusing to replace it")
    if strict and rejects:
        raise StrictError(f"--strict: {rejects[0]}")

    sources = sorted({p.source for p in planned}, key=lambda e: (split_of(e, cfg.validation_share) != "train", e))
    job = _job(store, pipeline, sources)
    for eid in sources:
        missing = set(job.cameras) - set(store_eps[eid]["cameras"])
        if missing:
            raise LtdataError(f"{store.root}: episode {eid!r} lacks camera(s) {sorted(missing)} that others have")
    job_dict = asdict(job)
    ds_fp = fingerprint({"job": job_dict, "publish": asdict(cfg), "format": fmt, **settings},
                        [f"{e}:{store_eps[e]['fingerprint']}" for e in sorted(store_eps)]
                        + [p.key for p in planned])
    info = {"ltdata_fingerprint": ds_fp, "format": fmt, "layout": cfg.layout, "store": str(store.root),
            "validation_share": cfg.validation_share, "job": job_dict, "collect_task": schema.LEROBOT_COLLECT_TASK,
            "split_rule": "blake2b-64(store episode id) / 2**64 < validation_share -> validation"}
    old_info = out / lr.SIDECAR_DIR / "info.json"
    if (append and not planned) or (not append and _sidecar_fingerprint(old_info) == ds_fp):
        summary = _existing_summary(out)
        return PublishReport(out, fmt, cfg.layout, summary["episodes"], summary["frames"], summary["tasks"], summary["splits"],
                             0, 0, True, rejects)

    partial = out.with_name(f".{out.name}{PARTIAL_SUFFIX}")
    by_source: dict[str, list[PlannedEpisode]] = {}
    for p in planned:
        by_source.setdefault(p.source, []).append(p)
    tasks = []
    for eid in sources:
        eps = tuple(by_source[eid])
        fp = fingerprint({"job": job_dict, "format": fmt, "episodes": [asdict(p) for p in eps], **settings},
                         [store_eps[eid]["fingerprint"]])
        tasks.append(SourceTask(store.root, eid, eps, job, format_, safe_child(partial / "pieces", eid), fp))
    results = _in_order(executor, tasks)
    stats = {"resumed": 0, "new": 0}

    def episodes() -> Iterator[PublishedEpisode]:
        for i, res in enumerate(results):
            rejects.extend(res.rejects)
            if strict and res.rejects:
                raise StrictError(f"--strict: {res.rejects[0]}")
            stats["resumed"] += res.resumed
            stats["new"] += len(res.episodes)
            if progress:
                progress(i + 1, len(tasks))
            yield from res.episodes

    root = partial / "dataset"
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    summary = format_.write(root, job, episodes(), info, out if append else None)
    if summary["episodes"] == 0:
        shutil.rmtree(partial, ignore_errors=True)
        first = f" (first: {rejects[0]})" if rejects else ""
        raise InputError(f"{store.root}: nothing to publish: every planned episode was rejected{first}")
    replace_dir(root, out)
    shutil.rmtree(partial, ignore_errors=True)
    store.write_rejects(STAGE, rejects)
    return PublishReport(out, fmt, cfg.layout, summary["episodes"], summary["frames"], summary["tasks"],
                         summary["splits"], stats["new"], stats["resumed"], False, rejects)


def _sidecar_fingerprint(path: Path) -> str | None:
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return info.get("ltdata_fingerprint") if isinstance(info, dict) else None


def _existing_summary(out: Path) -> dict[str, Any]:
    info = lr.read_info(out)
    side = json.loads((out / lr.SIDECAR_DIR / "info.json").read_text())
    return {"episodes": info["total_episodes"], "frames": info["total_frames"], "tasks": info["total_tasks"],
            "splits": {k: len(v) for k, v in side.get("splits", {}).items()}}


def _in_order(executor: Executor, tasks: list[SourceTask]) -> Iterator[SourceResult]:
    """The executor's results re-ordered to task order (bounded by how far workers run ahead)."""
    pending: dict[str, SourceResult] = {}
    order = iter(t.episode_id for t in tasks)
    want = next(order, None)
    for res in executor.map_unordered(publish_source, tasks, on_failure=_lost):
        pending[res.episode_id] = res
        while want is not None and want in pending:
            yield pending.pop(want)
            want = next(order, None)
