"""`ltdata relabel-join`: hindsight labels -> (segment, instruction) demonstrations in the store.

Each label (episode, start, end, free text) is mapped, for a whole batch at once with numpy/Arrow
(`relabel_map`): video time or frame number -> frame on the primary camera's timeline -> its capture
time -> the control steps it fully contains (a step k is [t_k, t_k + period]: its observation and
the action to the next tick). A segment never crosses a run gap. Rules and reject codes are in
docs/labels.md; exact duplicates merge into one segment (`relabel_segments`).

Incremental: every joined label file is recorded (path, content hash) in the segments sidecar; a
later run reads only new or changed files and merges them with the accepted labels kept from
before, so re-running is idempotent and a new batch does not redo the rest. A change of the label
options or of the store's episodes re-joins every recorded file. The driver runs in named phases:
plan (which files to read), read, map, merge and write, report.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..config import LabelsConfig, Pipeline
from ..errors import StrictError, UsageError
from ..labels.input import LABEL_INPUT_SCHEMA, STAGE, LabelFile
from ..labels.readers import read_label_file
from ..labels.text import cleaning_spec
from ..labels.timeline import Timelines, load_index
from ..locks import exclusive_lock
from ..progress import Progress, report
from ..schema import NS_PER_S, Reject
from ..store import SEGMENT_LABELS_FILE, SEGMENTS_META_FILE, Store, atomic_write_json, fingerprint, hash_file
from .relabel_map import Runs, map_labels
from .relabel_segments import LABEL_ENCODED, LABEL_SCHEMA, merge_encoded, merge_segments, sort_pieces, write_table

__all__ = ["LABEL_SCHEMA", "LABELS_FILE", "META_FILE", "RelabelReport", "merge_encoded", "merge_segments",
           "read_meta", "relabel_join"]

LABELS_FILE = SEGMENT_LABELS_FILE  # every accepted label piece, before duplicates are merged
META_FILE = SEGMENTS_META_FILE
META_VERSION = 1


@dataclass
class RelabelReport:
    store: Path
    files: int
    files_skipped: int
    labels_read: int
    accepted: int
    segments: int
    merged_duplicates: int
    split_labels: int
    episodes_indexed: int
    rejects: list[Reject] = field(default_factory=list)

    @property
    def segments_path(self) -> Path:
        return Store(self.store).segments_path

    def summary(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["store"] = str(self.store)
        d["rejects"] = len(self.rejects)
        return d


# ---------------------------------------------------------------------------- the stage


def _read_pieces(path: Path, files: dict[str, Any]) -> pa.Table | None:
    """The accepted pieces kept from earlier runs of these files (LABEL_ENCODED), None if unusable."""
    if not path.exists():
        return None
    strings = [f.name for f in LABEL_SCHEMA if f.type == pa.string()]
    try:
        table = pq.read_table(path, read_dictionary=strings, use_threads=False).combine_chunks()
    except (pa.ArrowInvalid, OSError):
        return None
    if not table.schema.equals(LABEL_ENCODED):
        return None
    src = (table.column("source_file").chunk(0) if table.num_rows
           else pa.DictionaryArray.from_arrays(pa.array([], pa.int32()), pa.array([], pa.string())))
    wanted = pc.is_in(src.dictionary, pa.array(list(files), pa.string())).to_numpy(zero_copy_only=False)
    return table.filter(pa.array(wanted[src.indices.to_numpy()]))


def read_meta(store: Store) -> dict[str, Any]:
    path = store.segments_meta_path
    return json.loads(path.read_text()) if path.exists() else {}


def _options_fingerprint(store: Store, episodes: pa.Table, config: LabelsConfig) -> str:
    eps = episodes.select(["episode_id", "fingerprint"]).sort_by("episode_id").combine_chunks()
    lines = pc.binary_join_element_wise(eps.column(0), eps.column(1), ":").combine_chunks()
    joined = pc.binary_join(pa.ListArray.from_arrays(pa.array([0, len(lines)], pa.int32()), lines), "\n")[0].as_py()
    ep_hash = hashlib.sha256((joined or "").encode())  # "\n".join(f"{episode}:{fingerprint}")
    options = {"labels": dataclasses.asdict(config), "control_rate_hz": store.control_rate_hz, "meta": META_VERSION}
    return fingerprint(options, [ep_hash.hexdigest()])


def relabel_join(
    store_path: str | Path,
    label_paths: list[str | Path],
    pipeline: Pipeline,
    *,
    strict: bool = False,
    replace: bool = False,
    progress: Progress | None = None,
) -> RelabelReport:
    """Join label files into the store's segments table (adding to earlier batches unless `replace`);
    the rules are the pipeline's ``labels`` section.

    Holds the store's lock for the whole join (ingest takes the same one): a second writer is refused."""
    store = Store.open(store_path)
    _check_config(pipeline.labels)
    with exclusive_lock(store.root, "store"):
        return _join(store, label_paths, pipeline.labels, strict, replace, progress)


def _check_config(config: LabelsConfig) -> None:
    if config.gap_policy not in ("split", "reject"):
        raise UsageError(f"labels.gap_policy {config.gap_policy!r}: use split or reject")
    if config.time_unit and config.time_unit not in ("s", "frame"):
        raise UsageError(f"labels.time_unit {config.time_unit!r}: use s or frame")
    if config.min_steps < 1:
        raise UsageError(f"labels.min_steps {config.min_steps}: a demonstration needs at least one full step")
    if config.max_instruction_bytes < 1:
        raise UsageError(f"labels.max_instruction_bytes {config.max_instruction_bytes}: must be at least 1")
    if not np.isfinite(config.clip_tolerance_s) or config.clip_tolerance_s < 0:
        raise UsageError(f"labels.clip_tolerance_s {config.clip_tolerance_s}: must be a finite number >= 0")


def _hash(path: str) -> str:
    return hash_file(Path(path)) if Path(path).is_file() else "missing"


@dataclass
class JoinPlan:
    """Which label files this run reads (`todo`) and which it keeps from earlier runs (`kept_files`)."""

    options_fp: str
    same_options: bool
    previous: dict[str, dict[str, Any]]  # the files recorded by earlier runs
    wanted: dict[str, None]  # every file this run covers, named or recorded
    hashes: dict[str, str]
    todo: list[str]
    kept_files: dict[str, dict[str, Any]]


def _plan(store: Store, episodes: pa.Table, label_paths: list[str | Path], config: LabelsConfig,
          replace: bool) -> JoinPlan:
    options_fp = _options_fingerprint(store, episodes, config)
    meta = {} if replace else read_meta(store)
    same_options = meta.get("options_fingerprint") == options_fp
    previous: dict[str, dict[str, Any]] = meta.get("files", {})
    wanted = {str(Path(p).resolve()): None for p in label_paths}
    if not same_options:  # options or episodes changed: every recorded file is joined again
        for f in previous:
            wanted.setdefault(f, None)
    hashes = {f: _hash(f) for f in wanted}
    todo = sorted(f for f in wanted if not (same_options and previous.get(f, {}).get("hash") == hashes[f]))
    kept_files = {f: previous[f] for f in previous if f not in todo and same_options}
    return JoinPlan(options_fp, same_options, previous, wanted, hashes, todo, kept_files)


def _kept_pieces(store: Store, plan: JoinPlan) -> pa.Table:
    """The accepted pieces of the kept files; when they cannot be read back (older layout, lost file),
    the plan is widened to join those files again."""
    kept = _read_pieces(store.segment_labels_path, plan.kept_files) if plan.kept_files else LABEL_ENCODED.empty_table()
    if kept is None:
        plan.todo, plan.kept_files = sorted(set(plan.todo) | set(plan.kept_files)), {}
        plan.wanted.update({f: None for f in plan.todo})
        plan.hashes.update({f: _hash(f) for f in plan.todo if f not in plan.hashes})
        kept = LABEL_ENCODED.empty_table()
    return kept


def _join(store: Store, label_paths: list[str | Path], config: LabelsConfig, strict: bool, replace: bool,
          progress: Progress | None) -> RelabelReport:
    episodes = store.episodes()
    plan = _plan(store, episodes, label_paths, config, replace)
    if not plan.todo and plan.same_options and store.segments_path.exists():  # nothing new: leave the store as it is
        return _unchanged(store, plan)
    kept_pieces = _kept_pieces(store, plan)
    files = _read_files(plan.todo, config, progress)
    rejects = [r for lf in files for r in lf.rejects]
    new_pieces, split, index_built = _map(store, episodes, files, config, rejects, progress)
    if strict and rejects:
        raise StrictError(f"--strict: {rejects[0]}" + (f" (and {len(rejects) - 1} more)" if len(rejects) > 1 else ""))
    all_pieces = sort_pieces(pa.concat_tables([kept_pieces, new_pieces]).combine_chunks())
    segments = merge_encoded(all_pieces)
    all_rejects = [r for r in store.rejects(STAGE) if r.file in plan.kept_files] + rejects
    files_meta = _files_meta(plan, files, new_pieces, rejects)
    _write(store, config, plan, files_meta, all_pieces, segments, all_rejects)
    return RelabelReport(store.root, len(files_meta), len(plan.wanted) - len(plan.todo),
                         sum(lf.labels.num_rows for lf in files), new_pieces.num_rows, segments.num_rows,
                         all_pieces.num_rows - segments.num_rows, split, index_built, all_rejects)


def _unchanged(store: Store, plan: JoinPlan) -> RelabelReport:
    """The report of a run with nothing new to join (the store is left as it is)."""
    kept_rejects = [r for r in store.rejects(STAGE) if r.file in plan.kept_files]
    n = pq.read_metadata(store.segments_path).num_rows
    labels = store.segment_labels_path
    pieces_n = pq.read_metadata(labels).num_rows if labels.exists() else n
    return RelabelReport(store.root, len(plan.previous), len(plan.wanted), 0, 0, n, pieces_n - n, 0, 0, kept_rejects)


def _read_files(todo: list[str], config: LabelsConfig, progress: Progress | None) -> list[LabelFile]:
    files = []
    for f in todo:
        files.append(read_label_file(Path(f), config.time_unit))
        report(progress, "read", 1)
    return files


def _map(store: Store, episodes: pa.Table, files: list[LabelFile], config: LabelsConfig, rejects: list[Reject],
         progress: Progress | None) -> tuple[pa.Table, int, int]:
    """The new files' labels mapped to pieces (their rejects appended to `rejects`): the pieces, how many
    labels were split at gaps, and how many episode timelines were (re)indexed."""
    pieces = [lf.labels for lf in files]
    batch = pa.concat_tables(pieces) if pieces else LABEL_INPUT_SCHEMA.empty_table()
    if not batch.num_rows:
        return LABEL_ENCODED.empty_table(), 0, 0
    episode_ids = sorted(episodes.column("episode_id").to_pylist())
    index, counts, index_built = load_index(store, episodes, progress=progress)
    timelines = Timelines.from_index(index, counts, episode_ids)
    runs = Runs.from_table(store.runs(), pa.array(episode_ids, pa.string()), round(NS_PER_S / store.control_rate_hz))
    mapped = map_labels(batch, episode_ids, timelines, runs, config)
    rejects.extend(mapped.rejects)
    return mapped.pieces, mapped.split, index_built


def _files_meta(plan: JoinPlan, files: list[LabelFile], new_pieces: pa.Table,
                rejects: list[Reject]) -> dict[str, dict[str, Any]]:
    """Every joined file's record for the sidecar: hash, labels, accepted pieces, rejects. A file that was not
    there (a mistyped path) is reported by this run only: recorded, it would be re-reported by every later join."""
    files_meta = dict(plan.kept_files)
    by_file_rejects: dict[str, int] = {}
    for r in rejects:
        by_file_rejects[r.file] = by_file_rejects.get(r.file, 0) + 1
    per_file = new_pieces.column("source_file").combine_chunks()
    counts = np.bincount(per_file.indices.to_numpy(), minlength=len(per_file.dictionary)).tolist()
    accepted_per_file = dict(zip(per_file.dictionary.to_pylist(), counts))
    for lf in files:
        f = str(lf.path)
        if plan.hashes.get(f, "missing") == "missing":
            continue
        files_meta[f] = {"hash": plan.hashes[f], "labels": lf.labels.num_rows,
                         "accepted_pieces": int(accepted_per_file.get(f, 0)), "rejects": by_file_rejects.get(f, 0)}
    return files_meta


def _write(store: Store, config: LabelsConfig, plan: JoinPlan, files_meta: dict[str, dict[str, Any]],
           all_pieces: pa.Table, segments: pa.Table, rejects: list[Reject]) -> None:
    write_table(store.segment_labels_path, all_pieces)
    write_table(store.segments_path, segments)
    store.write_rejects(STAGE, rejects)
    files_fp = sorted(f"{f}:{m['hash']}" for f, m in files_meta.items())
    atomic_write_json(store.segments_meta_path, {
        "version": META_VERSION,
        "text_cleaning": cleaning_spec(config.nfkc, config.lowercase),
        "labels_config": dataclasses.asdict(config),
        "options_fingerprint": plan.options_fp,
        "fingerprint": fingerprint({"options": plan.options_fp}, files_fp),
        "files": files_meta,
        "segments": segments.num_rows,
    })
