"""`ltdata ingest --from rlds DIR`: an RLDS (TFDS) dataset -> episodes of an ltdata store.

Each RLDS episode becomes one store episode with one run: its steps as synced steps (timing
synthetic from the step index at the pipeline's control rate, since RLDS records no rate), its
encoded images as an image-record frame source (``images.<camera>.parquet`` in the episode
directory, copied as they are, never re-encoded) and its instruction(s) as segments: one per
stretch of steps with the same non-empty instruction. The store then reads these episodes like
ingested ones, so `ltdata publish` and `ltdata relabel-join` work on them unchanged.

Keys default to the public Language-Table schema; `[rlds_import]` in the pipeline maps other
Open-X datasets (checked and read by ``formats.rlds.mapping``). Each episode is one task of the
executor (``map_ordered``): a worker validates it and writes its directory beside its place; the
parent, in read order, renames it into place or rejects it. Episodes with bad values are
rejected with their split and index (never dropped silently): read = imported + rejected, checked
at the end.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..config import LabelsConfig, Pipeline, RldsImportConfig
from ..errors import InputError, LtdataError, RejectError, StrictError
from ..executor import Executor, LocalExecutor, task_resources
from ..formats import rlds
from ..formats.rlds.mapping import EpisodeArrays, Layout, check_features, episode_arrays
from ..formats.rlds.spec import SPLIT_ALIASES
from ..labels.text import clean_text
from ..progress import Progress, report
from ..schema import NS_PER_S, Reason, Reject, Stage
from ..store import (
    FRAME_SCHEMA,
    EpisodeFiles,
    FrameSource,
    Store,
    StoreInfo,
    atomic_write_json,
    atomic_write_parquet,
    fingerprint,
    hash_file,
    new_tmp_dir,
    replace_dir,
    with_store_lock,
)
from ..sync.align import Aligned
from .ingest import EPISODE_TABLE_SCHEMA, RUN_TABLE_SCHEMA, run_rows, steps_table
from .relabel_join import LABEL_SCHEMA, merge_segments

STAGE = Stage.INGEST_RLDS
LATENCY_METHOD = "rlds"  # frames come already paired with their steps: no latency was applied
IMPORT_VERSION = 2  # in the episode fingerprints: v2 keeps per-step reward and is_terminal (a re-import rewrites)


# ---------------------------------------------------------------------------- one episode


def _safe_id(value: Any) -> str:
    text = value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "episode"


def _aligned(ep: EpisodeArrays, camera: str, period_ns: int) -> Aligned:
    """The episode as one run of synced steps; tick = step index, frame k = step k."""
    n = len(ep.images)
    idx = np.arange(n, dtype=np.int64)
    time_ns = idx * period_ns
    return Aligned(tick=idx, time_ns=time_ns, run=np.zeros(n, np.int32), step=idx.astype(np.int32),
                   effector=ep.effector, target=ep.target, action=ep.action, extra={},
                   frame_index={camera: idx}, capture_ns={camera: time_ns}, offset_ns={camera: np.zeros(n, np.int64)},
                   grid_ticks=n)


def _record(ep: EpisodeArrays, aligned: Aligned, camera: str, period_ns: int, source: dict[str, Any],
            fp: str) -> dict[str, Any]:
    """The episode's merge record: its episodes.parquet row and runs.parquet rows."""
    n = aligned.n_steps
    row = {"episode_id": ep.episode_id, "robot_id": "", "operator": "", "raw_dir": source["dataset"],
           "primary_camera": camera, "cameras": [camera], "n_steps": n, "n_runs": 1, "start_ns": 0,
           "end_ns": int(aligned.time_ns[-1]), "duration_s": n * period_ns / NS_PER_S, "latency_s": 0.0,
           "latency_method": LATENCY_METHOD, "fingerprint": fp, "metadata": json.dumps(source, sort_keys=True)}
    return {"row": row, "runs": run_rows(ep.episode_id, aligned)}


def _write_episode(store: Store, ep: EpisodeArrays, aligned: Aligned, camera: str, period_ns: int,
                   source: dict[str, Any], fp: str, runs: list[dict[str, Any]]) -> Path:
    """The episode directory written into a temp dir beside its place (images, steps, frame table,
    episode.json); the parent renames it into place (`replace_dir`) or deletes it."""
    n = aligned.n_steps
    idx, time_ns = aligned.tick, aligned.time_ns
    frames = pa.Table.from_arrays(
        [pa.array(idx), pa.nulls(n, pa.int64()), pa.array(time_ns / NS_PER_S), pa.array(idx), pa.nulls(n, pa.int64()),
         pa.array(time_ns), pa.array(time_ns), pa.array(idx)], schema=FRAME_SCHEMA)
    image_file = f"images.{camera}.parquet"
    final = store.episode_dir(ep.episode_id)
    tmp = new_tmp_dir(final.parent, ep.episode_id)
    try:
        atomic_write_parquet(tmp / image_file, pa.table({rlds.IMAGE_COLUMN: pa.array(ep.images, pa.binary())}))
        files = EpisodeFiles(tmp)
        atomic_write_parquet(files.steps, steps_table(ep.episode_id, aligned))
        atomic_write_parquet(files.frames(camera), frames)
        src = FrameSource("image_records", image_file, column=rlds.IMAGE_COLUMN, encoding=ep.encoding,
                          width=ep.width, height=ep.height)
        atomic_write_json(files.meta, {
            "episode_id": ep.episode_id,
            "raw_dir": source["dataset"],
            "fingerprint": fp,
            "control_rate_hz": NS_PER_S / period_ns,
            "metadata": source,
            "primary_camera": camera,
            "cameras": {camera: {"source": src.to_dict(), "codec": ep.encoding, "n_frames": n, "time_unit": "s",
                                 "clock": {"synthetic": "step index / control rate"},
                                 "latency": {"latency_s": 0.0, "method": LATENCY_METHOD, "stderr_s": None,
                                             "estimate_s": None},
                                 "frame_tolerance_ns": 0}},
            "counts": {"grid_ticks": n, "steps": n, "runs": 1, "dropped_steps": 0},
            "runs": runs,
            "rlds": ep.extras,
        })
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return tmp


def _label_rows(ep: EpisodeArrays, period_ns: int, source: dict[str, Any], row: int, annotator: str,
                nfkc: bool, lowercase: bool) -> list[dict[str, Any]]:
    """One label per stretch of equal, non-empty instructions (Language-Table: one per episode)."""
    out, start = [], 0
    texts = ep.instructions
    for i in range(1, len(texts) + 1):
        if i == len(texts) or texts[i] != texts[start]:
            if texts[start].strip():
                out.append({"episode_id": ep.episode_id, "run": 0, "first_step": start, "last_step": i - 1,
                            "n_steps": i - start, "start_ns": start * period_ns, "end_ns": (i - 1) * period_ns,
                            "instruction_raw": texts[start],
                            "instruction": clean_text(texts[start], nfkc=nfkc, lowercase=lowercase),
                            "annotator": annotator, "label_id": f"{source['split']}[{source['index']}]",
                            "source_file": source["dataset"], "source_row": row})
            start = i
    return out


# ---------------------------------------------------------------------------- the stage


@dataclass
class RldsImportReport:
    store: Path
    dataset: Path
    episodes_read: int
    episodes: int
    rejected_episodes: int
    resumed: int
    steps: int
    segments: int
    unlabeled_steps: int
    rejects: list[Reject]

    def summary(self) -> dict[str, Any]:
        return {"store": str(self.store), "dataset": str(self.dataset), "episodes_read": self.episodes_read,
                "episodes": self.episodes, "rejected_episodes": self.rejected_episodes, "resumed": self.resumed,
                "steps": self.steps, "segments": self.segments, "unlabeled_steps": self.unlabeled_steps,
                "rejects": len(self.rejects)}


def _dataset_hash(ds_dir: Path) -> str:
    """Metadata contents + shard names and sizes: cheap, and changes whenever the data does."""
    parts = [hash_file(ds_dir / f) for f in ("dataset_info.json", "features.json") if (ds_dir / f).exists()]
    parts += [f"{p.name}:{p.stat().st_size}" for p in sorted(ds_dir.iterdir()) if p.is_file() and "-of-" in p.name]
    return fingerprint({"files": parts})


@dataclass(frozen=True)
class _Source:
    """The checked dataset: where it is, how it maps onto the store, what it holds."""

    ds_dir: Path
    builder: Any
    layout: Layout
    splits: list[str]
    period_ns: int
    total: int  # episodes in the splits, by dataset_info.json


def _open_source(rlds_dir: str | Path, pipeline: Pipeline) -> _Source:
    """Open the dataset and check its features, rate and splits against the pipeline, before any work."""
    cfg = pipeline.rlds_import
    ds_dir = rlds.find_dataset(rlds_dir).resolve()
    builder = rlds.open_builder(ds_dir)
    layout = check_features(ds_dir, builder, cfg)
    rate = pipeline.sync.control_rate_hz
    declared = (builder.info.metadata or {}).get("control_rate_hz")
    if declared is not None and float(declared) != float(rate):
        raise InputError(f"{ds_dir}: the dataset says control_rate_hz={declared} but the pipeline says {rate:g} Hz; "
                         "use a pipeline (or --control-rate) with the dataset's rate")
    have = set(builder.info.splits)
    # "val" and "validation" name the same split (ltdata wrote "validation" before it followed Open-X's "val")
    splits = [s if s in have or SPLIT_ALIASES.get(s) not in have else SPLIT_ALIASES[s]
              for s in cfg.splits] or sorted(have)
    unknown = sorted(set(splits) - set(builder.info.splits))
    if unknown:
        raise InputError(f"{ds_dir}: no split(s) {unknown}; the dataset has {sorted(builder.info.splits)}")
    total = sum(builder.info.splits[s].num_examples for s in splits)
    return _Source(ds_dir, builder, layout, splits, round(NS_PER_S / rate), total)


@dataclass(frozen=True)
class EpisodeTask:
    """One RLDS episode to import (what a worker needs)."""

    store_root: Path
    layout: Layout
    cfg: RldsImportConfig
    labels: LabelsConfig
    top: dict[str, Any]
    steps: dict[str, np.ndarray]
    eid: str
    source: dict[str, Any]  # dataset, split, index, rlds_episode_id
    row: int  # the episode's position in the whole read (its labels' source_row)
    period_ns: int
    fingerprint: str

    @property
    def where(self) -> str:
        return f"{self.source['dataset']} [{self.source['split']}[{self.source['index']}]]"


@dataclass
class EpisodeResult:
    """A worker's answer: the reject, or the merge record, labels and the written (temp) directory."""

    task: EpisodeTask
    reject: Reject | None = None
    record: dict[str, Any] = field(default_factory=dict)
    labels: list[dict[str, Any]] = field(default_factory=list)
    unlabeled: int = 0
    written: Path | None = None  # None: resumed (the store already holds this episode as it is)


@task_resources(num_cpus=1, memory_mb=1024)  # one episode's arrays, already read by the parent (docs/scale.md)
def import_episode(task: EpisodeTask) -> EpisodeResult:
    """Validate one episode and write its directory into a temp dir (a worker; the parent decides)."""
    try:
        ep = episode_arrays(task.layout, task.cfg, task.top, task.steps, task.eid, task.where)
    except RejectError as exc:
        return EpisodeResult(task, reject=exc.reject)
    store = Store(task.store_root)
    camera = task.cfg.camera
    aligned = _aligned(ep, camera, task.period_ns)
    rec = _record(ep, aligned, camera, task.period_ns, task.source, task.fingerprint)
    meta_path = store.episode_files(task.eid).meta
    written = None
    if not (meta_path.exists() and json.loads(meta_path.read_text()).get("fingerprint") == task.fingerprint):
        written = _write_episode(store, ep, aligned, camera, task.period_ns, task.source, task.fingerprint,
                                 rec["runs"])
    pieces = _label_rows(ep, task.period_ns, task.source, task.row, task.cfg.annotator, task.labels.nfkc,
                         task.labels.lowercase)
    return EpisodeResult(task, None, rec, pieces, len(ep.images) - sum(p["n_steps"] for p in pieces), written)


def _tasks(src: _Source, store: Store, pipeline: Pipeline) -> Iterator[EpisodeTask]:
    """Every episode of the splits, in file order, as it is read."""
    cfg = pipeline.rlds_import
    ds_hash = _dataset_hash(src.ds_dir)
    rate = pipeline.sync.control_rate_hz
    cfg_fp = {"rlds_import": cfg.__dict__, "rate": rate, "labels": pipeline.labels.__dict__, "version": IMPORT_VERSION}
    row = 0
    for split in src.splits:
        for index, (top, steps) in enumerate(rlds.iter_episodes(src.builder, split, [src.layout.image])):
            eid = _safe_id(top[src.layout.episode_id]) if src.layout.episode_id else f"{split}-{index:06d}"
            source = {"dataset": str(src.ds_dir), "split": split, "index": index, "rlds_episode_id": eid}
            yield EpisodeTask(store.root, src.layout, cfg, pipeline.labels, top, steps, eid, source, row,
                              src.period_ns, fingerprint(cfg_fp, [ds_hash, split, str(index)]))
            row += 1


@dataclass
class _Imported:
    """The import so far, in read order: episode records by id, labels, rejects, counts."""

    ds_dir: Path
    records: dict[str, dict[str, Any]] = field(default_factory=dict)
    labels: list[dict[str, Any]] = field(default_factory=list)
    rejects: list[Reject] = field(default_factory=list)
    read: int = 0
    resumed: int = 0
    unlabeled: int = 0

    def take(self, res: EpisodeResult, store: Store, strict: bool) -> None:
        """Keep an episode (its directory renamed into place), or reject it (a second use of an id too)."""
        self.read += 1
        t = res.task
        at = f"{t.source['split']}[{t.source['index']}]"
        why = res.reject
        if t.eid in self.records:
            why = Reject(STAGE, str(self.ds_dir), at, Reason.DUPLICATE_EPISODE.value,
                         f"episode id {t.eid!r} already used by {self.records[t.eid]['where']}")
        if why is not None:
            if res.written is not None:
                shutil.rmtree(res.written, ignore_errors=True)
            record = f"{at} {t.eid}" + (f" {why.record}" if why.record else "")
            self.rejects.append(Reject(STAGE, str(self.ds_dir), record, why.reason, why.message))
            if strict:
                raise StrictError(f"--strict: {self.rejects[-1]}") from None
            return
        if res.written is None:
            self.resumed += 1
        else:
            replace_dir(res.written, store.episode_dir(t.eid))
        self.records[t.eid] = {**res.record, "where": at}
        self.unlabeled += res.unlabeled
        self.labels.extend(res.labels)


@with_store_lock("out")  # one writer per store, as plain ingest
def import_rlds(rlds_dir: str | Path, out: str | Path, pipeline: Pipeline, *, executor: Executor | None = None,
                strict: bool = False, progress: Progress | None = None) -> RldsImportReport:
    """Import every episode of the RLDS dataset at `rlds_dir` into the store at `out`.

    Phases: open and check the dataset, run one task per episode (the executor, in read order),
    keep or reject each result, merge the store's tables, report."""
    src = _open_source(rlds_dir, pipeline)
    executor = executor or LocalExecutor(1)
    executor.check_paths([], [Path(out)])  # the parent reads the dataset; workers write into the store
    store = Store.create(out, StoreInfo(control_rate_hz=pipeline.sync.control_rate_hz, pipeline=pipeline.to_dict()))
    done = _Imported(src.ds_dir)
    for res in executor.map_ordered(import_episode, _tasks(src, store, pipeline)):
        done.take(res, store, strict)
        report(progress, "import", done=done.read, total=src.total)
    if done.read != len(done.records) + len(done.rejects):  # every episode read is imported or rejected
        raise LtdataError(f"{src.ds_dir}: read {done.read} episodes but imported {len(done.records)} and rejected "
                          f"{len(done.rejects)}")
    if done.read != src.total:
        raise InputError(f"{src.ds_dir}: dataset_info.json lists {src.total} episodes in {src.splits} but {done.read} "
                         "were read")
    n_segments = _merge(store, src.ds_dir, done.records, done.labels, done.rejects)
    steps = sum(r["row"]["n_steps"] for r in done.records.values())
    return RldsImportReport(store.root, src.ds_dir, done.read, len(done.records), len(done.rejects), done.resumed,
                            steps, n_segments, done.unlabeled, done.rejects)


def _merge(store: Store, ds_dir: Path, records: dict[str, dict[str, Any]], labels: list[dict[str, Any]],
           rejects: list[Reject]) -> int:
    """Consolidated tables: this import's episodes and segments replace theirs; other sources' episodes stay,
    earlier imports of this dataset that are no longer in it (e.g. now rejected) go."""
    rows = {eid: rec["row"] for eid, rec in records.items()}
    runs = {eid: rec["runs"] for eid, rec in records.items()}
    old_eps = store.episodes_path
    if old_eps.exists():
        old_runs = pq.read_table(store.runs_path).to_pylist() if store.runs_path.exists() else []
        for old in pq.read_table(old_eps).to_pylist():
            eid = old["episode_id"]
            if eid in rows:
                continue
            if old["raw_dir"] == str(ds_dir):
                shutil.rmtree(store.episode_dir(eid), ignore_errors=True)
            elif store.episode_files(eid).meta.exists():
                rows[eid] = old
                runs[eid] = [r for r in old_runs if r["episode_id"] == eid]
    order = sorted(rows)
    atomic_write_parquet(store.episodes_path,
                         pa.Table.from_pylist([rows[e] for e in order], schema=EPISODE_TABLE_SCHEMA))
    atomic_write_parquet(store.runs_path,
                         pa.Table.from_pylist([r for e in order for r in runs[e]], schema=RUN_TABLE_SCHEMA))
    segments = merge_segments(pa.Table.from_pylist(labels, schema=LABEL_SCHEMA))
    old_seg = store.segments()
    if old_seg is not None:
        others = pa.array(sorted(set(rows) - set(records)), pa.string())
        keep = old_seg.filter(pc.is_in(old_seg.column("episode_id"), others))
        segments = pa.concat_tables([keep.cast(segments.schema), segments]).sort_by(
            [(c, "ascending") for c in ("episode_id", "run", "first_step", "last_step")])
    atomic_write_parquet(store.segments_path, segments)
    store.write_rejects(STAGE, rejects)
    return segments.num_rows
