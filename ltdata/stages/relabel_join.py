"""`ltdata relabel-join`: hindsight labels -> (segment, instruction) demonstrations in the store.

Each label (episode, start, end, free text) is mapped, for a whole batch at once with numpy/Arrow:
video time or frame number -> frame on the primary camera's timeline -> its capture time -> the
control steps it fully contains (a step k is [t_k, t_k + period]: its observation and the action
to the next tick). A segment never crosses a run gap. Rules and reject codes are in docs/labels.md.

Incremental: every joined label file is recorded (path, content hash) in the segments sidecar; a
later run reads only new or changed files and merges them with the accepted labels kept from
before, so re-running is idempotent and a new batch does not redo the rest. A change of the label
options or of the store's episodes re-joins every recorded file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..config import LabelsConfig
from ..errors import LtdataError
from ..labels.readers import LABEL_INPUT_SCHEMA, STAGE, read_label_file
from ..labels.text import clean_array, cleaning_spec
from ..labels.timeline import Timelines, load_index
from ..schema import NS_PER_S, Reason, Reject
from ..store import SEGMENT_SCHEMA, SEGMENTS_FILE, SEGMENTS_META_FILE, Store, atomic_write_json, atomic_write_parquet, fingerprint, hash_file

LABELS_FILE = "segment_labels.parquet"  # every accepted label piece, before duplicates are merged
META_FILE = SEGMENTS_META_FILE
META_VERSION = 1

# One row per accepted label piece (a label split at a gap gives one piece per run).
LABEL_SCHEMA = pa.schema([f for f in SEGMENT_SCHEMA if f.name not in ("segment_id", "count")])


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

    def summary(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["store"] = str(self.store)
        d["rejects"] = len(self.rejects)
        return d


# ---------------------------------------------------------------------------- mapping


@dataclass
class Runs:
    """The store's runs per episode code: steps of run r are at start_ns[r] + k * period, k < n[r]."""

    first: np.ndarray  # per episode: index of its first run
    count: np.ndarray  # per episode: number of runs
    run: np.ndarray
    start_ns: np.ndarray
    n_steps: np.ndarray
    period_ns: int

    @classmethod
    def from_table(cls, runs: pa.Table, episode_ids: pa.Array, period_ns: int) -> Runs:
        codes = pc.index_in(runs.column("episode_id"), episode_ids).fill_null(-1).to_numpy()
        keep = codes >= 0
        run = runs.column("run").to_numpy()[keep]
        codes = codes[keep]
        order = np.lexsort((run, codes))
        start = runs.column("start_ns").to_numpy()[keep][order]
        end = runs.column("end_ns").to_numpy()[keep][order]
        n = runs.column("n_steps").to_numpy()[keep][order]
        bad = np.flatnonzero(end != start + (n - 1) * period_ns)
        if bad.size:
            raise LtdataError(f"runs.parquet: run {int(run[order][bad[0]])} of episode {episode_ids[int(codes[order][bad[0]])]} "
                              f"is not {period_ns} ns steps apart; the store does not match its control rate")
        count = np.bincount(codes, minlength=len(episode_ids))
        first = np.concatenate([[0], np.cumsum(count)[:-1]])
        return cls(first, count, run[order], start, n, period_ns)

    def synced_range(self) -> tuple[np.ndarray, np.ndarray]:
        """Per episode: first tick and the end of the last step (empty episodes: [0, 0))."""
        has = self.count > 0
        lo = np.zeros(self.count.size, np.int64)
        hi = np.zeros(self.count.size, np.int64)
        last = self.first + self.count - 1
        lo[has] = self.start_ns[self.first[has]]
        hi[has] = self.start_ns[last[has]] + self.n_steps[last[has]] * self.period_ns
        return lo, hi


@dataclass
class Mapped:
    pieces: pa.Table  # LABEL_SCHEMA
    rejects: list[Reject]
    split: int


class _Verdicts:
    """The first failing rule of each label, with a message per rejected label."""

    def __init__(self, n: int):
        self.reason = np.full(n, -1, np.int64)
        self.codes: list[Reason] = []
        self.messages: dict[int, list[Callable[[int], str]]] = {}

    def mark(self, mask: np.ndarray, reason: Reason, message: Callable[[int], str]) -> None:
        new = mask & (self.reason < 0)
        if not new.any():
            return
        self.codes.append(reason)
        self.reason[new] = len(self.codes) - 1
        self.messages[len(self.codes) - 1] = [message]

    @property
    def ok(self) -> np.ndarray:
        return self.reason < 0

    def rejects(self, labels: pa.Table) -> list[Reject]:
        bad = np.flatnonzero(self.reason >= 0)
        files = labels.column("source_file").take(pa.array(bad)).to_pylist()
        rows = labels.column("source_row").take(pa.array(bad)).to_pylist()
        ids = labels.column("label_id").take(pa.array(bad)).to_pylist()
        return [Reject(STAGE, f, _record(r, lid), self.codes[self.reason[i]].value, self.messages[self.reason[i]][0](i))
                for i, f, r, lid in zip(bad.tolist(), files, rows, ids)]


def _record(row: int, label_id: str | None) -> str:
    return f"row {row}" + (f" ({label_id})" if label_id else "")


def map_labels(labels: pa.Table, episode_ids: list[str], timelines: Timelines, runs: Runs, config: LabelsConfig) -> Mapped:
    """Map a batch of raw labels to step ranges; every label is accepted (maybe split) or rejected."""
    n = labels.num_rows
    period = runs.period_ns
    ids = pa.array(episode_ids, pa.string())
    code = pc.index_in(labels.column("episode_id"), ids).fill_null(-1).to_numpy()
    start = labels.column("start").to_numpy(zero_copy_only=False)
    end = labels.column("end").to_numpy(zero_copy_only=False)
    unit = labels.column("unit")
    is_frame = pc.fill_null(pc.equal(unit, "frame"), False).to_numpy(zero_copy_only=False)
    no_unit = pc.is_null(unit).to_numpy(zero_copy_only=False)
    text = clean_array(labels.column("instruction_raw"), nfkc=config.nfkc, lowercase=config.lowercase)
    empty = pc.fill_null(pc.equal(pc.utf8_length(text), 0), True).to_numpy(zero_copy_only=False)
    eids = labels.column("episode_id").to_numpy(zero_copy_only=False)
    v = _Verdicts(n)
    v.mark(code < 0, Reason.UNKNOWN_EPISODE, lambda i: f"episode {eids[i]!r} is not in the store")
    v.mark(no_unit, Reason.BAD_TIME_UNIT, lambda i: "unit is not one of s|frame")
    with np.errstate(invalid="ignore"):
        v.mark(~np.isfinite(start) | ~np.isfinite(end) | ~(end > start), Reason.BAD_RANGE,
               lambda i: f"end {end[i]:g} <= start {start[i]:g}" if np.isfinite(start[i]) and np.isfinite(end[i]) else "start/end is not a number")
    v.mark(empty, Reason.EMPTY_TEXT, lambda i: f"instruction {labels.column('instruction_raw')[i].as_py()!r} is empty after cleaning")

    e = np.where(code >= 0, code, 0)
    tol_ns = int(round(config.clip_tolerance_s * NS_PER_S))
    frame_ns = timelines.frame_ns[e]
    last_frame = timelines.n_frames[e] - 1
    # Overhang beyond the video, in ns, then the frames shown at start and end.
    s_ns = np.rint(np.nan_to_num(start) * NS_PER_S).astype(np.int64)
    e_ns = np.rint(np.nan_to_num(end) * NS_PER_S).astype(np.int64)
    f0 = np.rint(np.nan_to_num(start)).astype(np.int64)
    f1 = np.rint(np.nan_to_num(end)).astype(np.int64)
    over_lo = np.where(is_frame, np.maximum(0, -f0) * frame_ns, np.maximum(0, -s_ns))
    over_hi = np.where(is_frame, np.maximum(0, f1 - last_frame) * frame_ns,
                       np.maximum(0, e_ns - (timelines.video_end_ns[e] + frame_ns)))
    v.mark((over_lo > tol_ns) | (over_hi > tol_ns), Reason.OUTSIDE_EPISODE,
           lambda i: f"{max(over_lo[i], over_hi[i]) / 1e9:.3f} s outside the video (tolerance {config.clip_tolerance_s:g} s)")
    frame0 = np.where(is_frame, np.clip(f0, 0, last_frame), timelines.frame_at(e, s_ns))
    frame1 = np.where(is_frame, np.clip(f1, 0, last_frame), timelines.frame_at(e, e_ns))
    cs = timelines.capture_of_frame(e, frame0)
    ce = timelines.capture_of_frame(e, frame1)
    lo, hi = runs.synced_range()
    out_lo, out_hi = lo[e] - cs, ce - hi[e]
    v.mark((out_lo > tol_ns) | (out_hi > tol_ns) | (ce <= lo[e]) | (cs >= hi[e]), Reason.OUTSIDE_EPISODE,
           lambda i: f"capture range [{cs[i]}, {ce[i]}] ns is {max(out_lo[i], out_hi[i]) / 1e9:.3f} s outside the synced steps "
                     f"[{lo[e[i]]}, {hi[e[i]]}] ns (tolerance {config.clip_tolerance_s:g} s)")

    # Every (label, run of its episode) pair: the full steps of that run inside [cs, ce].
    cand = np.flatnonzero(v.ok)
    rep = runs.count[e[cand]]
    li = np.repeat(cand, rep)
    pos = np.arange(li.size) - np.repeat(np.cumsum(rep) - rep, rep)
    ri = runs.first[e[li]] + pos
    r_start, r_n = runs.start_ns[ri], runs.n_steps[ri]
    k0 = np.maximum(0, -((r_start - cs[li]) // period))  # ceil((cs - start) / period)
    k1 = np.minimum(r_n - 1, (ce[li] - r_start) // period - 1)
    full = k1 >= k0
    touches = (ce[li] > r_start) & (cs[li] < r_start + r_n * period)
    n_pieces = np.bincount(li[full], minlength=n)
    n_touch = np.bincount(li[touches], minlength=n)
    long_enough = full & (k1 - k0 + 1 >= config.min_steps)
    n_long = np.bincount(li[long_enough], minlength=n)
    v.mark(v.ok & (n_pieces == 0) & (n_touch == 0), Reason.SPANS_GAP, lambda i: "lies entirely in a gap between runs of synced steps")
    v.mark(v.ok & (n_pieces == 0), Reason.TOO_SHORT, lambda i: f"contains no full {period / 1e9:g} s step")
    if config.gap_policy == "reject":
        v.mark(v.ok & (n_pieces > 1), Reason.SPANS_GAP,
               lambda i: f"spans a gap between runs ({int(n_pieces[i])} runs); gap_policy = reject")
    v.mark(v.ok & (n_long == 0), Reason.TOO_SHORT,
           lambda i: f"{int(np.max(np.where(li == i, k1 - k0 + 1, 0)))} full step(s) < min_steps {config.min_steps}")
    rejects = v.rejects(labels)

    accepted = v.ok[li] & long_enough
    # Pieces of a split label that are too short: reported, the rest of the label is kept.
    short = v.ok[li] & full & ~long_enough
    if short.any():
        for j in np.flatnonzero(short).tolist():
            i = int(li[j])
            rejects.append(Reject(STAGE, labels.column("source_file")[i].as_py(),
                                  _record(labels.column("source_row")[i].as_py(), labels.column("label_id")[i].as_py()) + f" run {int(runs.run[ri[j]])}",
                                  Reason.TOO_SHORT.value, f"part after a gap has {int(k1[j] - k0[j] + 1)} step(s) < min_steps {config.min_steps}"))
    split = int(np.count_nonzero(v.ok & (n_pieces > 1)))
    take = pa.array(li[accepted])
    cols = {
        "episode_id": labels.column("episode_id").take(take),
        "run": pa.array(runs.run[ri[accepted]].astype(np.int64)),
        "first_step": pa.array(k0[accepted].astype(np.int64)),
        "last_step": pa.array(k1[accepted].astype(np.int64)),
        "n_steps": pa.array((k1 - k0 + 1)[accepted].astype(np.int64)),
        "start_ns": pa.array(r_start[accepted] + k0[accepted] * period),
        "end_ns": pa.array(r_start[accepted] + k1[accepted] * period),
        "instruction_raw": labels.column("instruction_raw").take(take),
        "instruction": text.take(take),
        "annotator": labels.column("annotator").take(take),
        "label_id": labels.column("label_id").take(take),
        "source_file": labels.column("source_file").take(take),
        "source_row": labels.column("source_row").take(take),
    }
    return Mapped(pa.table(cols, schema=LABEL_SCHEMA), rejects, split)


# ---------------------------------------------------------------------------- merging


def _text_hashes(instructions: pa.Array) -> pa.Array:
    """Stable 40-bit hash per string (13 decimal digits), vectorized over the UTF-8 bytes (polynomial mod 2^64)."""
    instructions = instructions.cast(pa.large_string()) if instructions.type == pa.string() else instructions
    offsets = np.frombuffer(instructions.buffers()[1], np.int64)[instructions.offset: instructions.offset + len(instructions) + 1]
    data = np.frombuffer(instructions.buffers()[2], np.uint8) if instructions.buffers()[2] is not None else np.zeros(0, np.uint8)
    lengths = np.diff(offsets)
    sel = data[offsets[0]:offsets[-1]].astype(np.uint64)
    pos = np.arange(sel.size) - np.repeat(offsets[:-1] - offsets[0], lengths)
    with np.errstate(over="ignore"):
        powers = np.cumprod(np.full(int(lengths.max(initial=0)) + 1, 1099511628211, np.uint64))
        terms = (sel + np.uint64(1)) * powers[pos]
        h = np.zeros(lengths.size, np.uint64)
        nonempty = lengths > 0
        h[nonempty] = np.add.reduceat(terms, (offsets[:-1] - offsets[0])[nonempty]) if sel.size else 0
        h = (h ^ (h >> np.uint64(29))) * np.uint64(0xBF58476D1CE4E5B9)
        h ^= lengths.astype(np.uint64)
    short = (h >> np.uint64(24)).astype(np.int64)
    return pc.utf8_lpad(pc.cast(pa.array(short), pa.string()), 13, "0")


def _hashes_of_distinct(values: pa.Array) -> pa.Array:
    enc = values.dictionary_encode()
    return pc.take(_text_hashes(enc.dictionary), enc.indices)


def merge_segments(pieces: pa.Table) -> pa.Table:
    """Exact duplicates (episode, run, step range, cleaned text) -> one row with their count.

    The kept row is the first in (source file, source row) order, so the result does not depend
    on the order files were joined in.
    """
    if pieces.num_rows == 0:
        return SEGMENT_SCHEMA.empty_table()
    pieces = pieces.sort_by([("source_file", "ascending"), ("source_row", "ascending"), ("run", "ascending")])
    keys = ["episode_id", "run", "first_step", "last_step", "instruction"]
    order = pieces.append_column("_order", pa.array(np.arange(pieces.num_rows, dtype=np.int64)))
    groups = order.select(keys + ["_order"]).group_by(keys, use_threads=False).aggregate([("_order", "min"), ("_order", "count")])
    first = groups.column("_order_min").combine_chunks()
    out = pieces.take(first)
    seg_id = pc.binary_join_element_wise(
        out.column("episode_id"), pc.cast(out.column("run"), pa.string()),
        pc.binary_join_element_wise(pc.cast(out.column("first_step"), pa.string()), pc.cast(out.column("last_step"), pa.string()), "-"),
        _hashes_of_distinct(out.column("instruction").combine_chunks()), "/")
    out = out.append_column("segment_id", seg_id).append_column("count", groups.column("_order_count").cast(pa.int64()))
    out = out.select(SEGMENT_SCHEMA.names).cast(SEGMENT_SCHEMA)
    return out.sort_by([("episode_id", "ascending"), ("run", "ascending"), ("first_step", "ascending"),
                        ("last_step", "ascending"), ("instruction", "ascending")])


# ---------------------------------------------------------------------------- the stage


def read_meta(store: Store) -> dict[str, Any]:
    path = store.root / META_FILE
    return json.loads(path.read_text()) if path.exists() else {}


def _options_fingerprint(store: Store, episodes: pa.Table, config: LabelsConfig) -> str:
    eps = episodes.select(["episode_id", "fingerprint"]).sort_by("episode_id")
    ep_hash = hashlib.sha256("\n".join(f"{a}:{b}" for a, b in zip(eps.column(0).to_pylist(), eps.column(1).to_pylist())).encode())
    return fingerprint({"labels": dataclasses.asdict(config), "control_rate_hz": store.control_rate_hz, "meta": META_VERSION},
                       [ep_hash.hexdigest()])


def relabel_join(
    store_path: str | Path,
    label_paths: list[str | Path],
    config: LabelsConfig,
    *,
    strict: bool = False,
    replace: bool = False,
    progress: Callable[[str, int], None] | None = None,
) -> RelabelReport:
    """Join label files into the store's segments table (adding to earlier batches unless `replace`)."""
    store = Store.open(store_path)
    if config.gap_policy not in ("split", "reject"):
        raise LtdataError(f"labels.gap_policy {config.gap_policy!r}: use split or reject")
    if config.time_unit and config.time_unit not in ("s", "frame"):
        raise LtdataError(f"labels.time_unit {config.time_unit!r}: use s or frame")
    if config.min_steps < 1:
        raise LtdataError(f"labels.min_steps {config.min_steps}: a demonstration needs at least one full step")
    episodes = store.episodes()
    options_fp = _options_fingerprint(store, episodes, config)
    meta = {} if replace else read_meta(store)
    same_options = meta.get("options_fingerprint") == options_fp
    previous: dict[str, dict[str, Any]] = meta.get("files", {})
    wanted = {str(Path(p).resolve()): None for p in label_paths}
    if not same_options:  # options or episodes changed: every recorded file is joined again
        for f in previous:
            wanted.setdefault(f, None)
    hashes = {f: (hash_file(Path(f)) if Path(f).is_file() else "missing") for f in wanted}
    todo = [f for f in wanted if not (same_options and previous.get(f, {}).get("hash") == hashes[f])]
    kept_files = {f: previous[f] for f in previous if f not in todo and same_options}

    if not todo and same_options and (store.root / SEGMENTS_FILE).exists():  # nothing new: leave the store as it is
        kept_rejects = [r for r in store.rejects(STAGE) if r.file in kept_files]
        n = pq.read_metadata(store.root / SEGMENTS_FILE).num_rows
        pieces_n = pq.read_metadata(store.root / LABELS_FILE).num_rows if (store.root / LABELS_FILE).exists() else n
        return RelabelReport(store.root, len(previous), len(wanted), 0, 0, n, pieces_n - n, 0, 0, kept_rejects)

    files, rejects = [], []
    for f in todo:
        lf = read_label_file(Path(f), config.time_unit)
        files.append(lf)
        rejects.extend(lf.rejects)
        if progress:
            progress("read", 1)
    labels_read = sum(lf.labels.num_rows for lf in files)
    index_built = 0
    pieces = [lf.labels for lf in files]
    batch = pa.concat_tables(pieces) if pieces else LABEL_INPUT_SCHEMA.empty_table()
    episode_ids = sorted(episodes.column("episode_id").to_pylist())
    split = 0
    if batch.num_rows:
        index, counts, index_built = load_index(store, episodes, progress=(lambda k: progress("index", k)) if progress else None)
        timelines = Timelines.from_index(index, counts, episode_ids)
        runs = Runs.from_table(store.runs(), pa.array(episode_ids, pa.string()), round(NS_PER_S / store.control_rate_hz))
        mapped = map_labels(batch, episode_ids, timelines, runs, config)
        new_pieces, split = mapped.pieces, mapped.split
        rejects.extend(mapped.rejects)
    else:
        new_pieces = LABEL_SCHEMA.empty_table()
    if strict and rejects:
        raise LtdataError(f"--strict: {rejects[0]}" + (f" (and {len(rejects) - 1} more)" if len(rejects) > 1 else ""))

    old = store.root / LABELS_FILE
    parts = [new_pieces]
    if kept_files and old.exists():
        prev = pq.read_table(old)
        if prev.schema.equals(LABEL_SCHEMA):
            parts.insert(0, prev.filter(pc.is_in(prev.column("source_file"), pa.array(list(kept_files), pa.string()))))
    all_pieces = pa.concat_tables(parts).sort_by([("source_file", "ascending"), ("source_row", "ascending"), ("run", "ascending")])
    segments = merge_segments(all_pieces)
    old_rejects = [r for r in store.rejects(STAGE) if r.file in kept_files]
    all_rejects = old_rejects + rejects

    files_meta = dict(kept_files)
    by_file_rejects: dict[str, int] = {}
    for r in rejects:
        by_file_rejects[r.file] = by_file_rejects.get(r.file, 0) + 1
    counts = pc.value_counts(new_pieces.column("source_file").combine_chunks()) if new_pieces.num_rows else pa.array([])
    accepted_per_file = {c["values"].as_py(): c["counts"].as_py() for c in counts}
    for lf in files:
        f = str(lf.path)
        files_meta[f] = {"hash": hashes.get(f, "missing"), "labels": lf.labels.num_rows,
                         "accepted_pieces": int(accepted_per_file.get(f, 0)), "rejects": by_file_rejects.get(f, 0)}
    atomic_write_parquet(old, all_pieces)
    atomic_write_parquet(store.root / SEGMENTS_FILE, segments)
    store.write_rejects(STAGE, all_rejects)
    atomic_write_json(store.root / META_FILE, {
        "version": META_VERSION,
        "text_cleaning": cleaning_spec(config.nfkc, config.lowercase),
        "labels_config": dataclasses.asdict(config),
        "options_fingerprint": options_fp,
        "fingerprint": fingerprint({"options": options_fp}, sorted(f"{f}:{m['hash']}" for f, m in files_meta.items())),
        "files": files_meta,
        "segments": segments.num_rows,
    })
    return RelabelReport(store.root, len(files_meta), len(wanted) - len(todo), labels_read, new_pieces.num_rows,
                         segments.num_rows, all_pieces.num_rows - segments.num_rows, split, index_built, all_rejects)
