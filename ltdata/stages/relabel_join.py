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
from ..errors import LtdataError, StrictError
from ..ids import id_problem
from ..locks import exclusive_lock
from ..labels.readers import LABEL_INPUT_SCHEMA, STAGE, read_label_file
from ..labels.text import clean_encoded, cleaning_spec
from ..labels.timeline import Timelines, load_index
from ..schema import NS_PER_S, Reason, Reject
from ..store import SEGMENT_SCHEMA, SEGMENTS_FILE, SEGMENTS_META_FILE, Store, atomic_write_json, atomic_write_parquet, fingerprint, hash_file

# Label times beyond these are no time on a collect video (11.6 days, a billion frames): bad_range. They
# also bound every later step, so nanosecond times stay far inside int64.
MAX_LABEL_TIME_S = 1e6
MAX_LABEL_FRAME = 1e9
LABELS_FILE = "segment_labels.parquet"  # every accepted label piece, before duplicates are merged
META_FILE = SEGMENTS_META_FILE
META_VERSION = 1

# One row per accepted label piece (a label split at a gap gives one piece per run).
LABEL_SCHEMA = pa.schema([f for f in SEGMENT_SCHEMA if f.name not in ("segment_id", "count")])


def _encoded(schema: pa.Schema, plain: tuple[str, ...] = ()) -> pa.Schema:
    """The schema with its string columns dictionary-encoded (cheap to take, sort and write)."""
    return pa.schema([pa.field(f.name, pa.dictionary(pa.int32(), f.type)) if f.type == pa.string() and f.name not in plain else f
                      for f in schema])


# In memory, label pieces and segments keep their strings dictionary-encoded; the files are written
# without the Arrow schema so they read back as SEGMENT_SCHEMA / LABEL_SCHEMA (plain strings).
LABEL_ENCODED = _encoded(LABEL_SCHEMA)
SEGMENT_ENCODED = _encoded(SEGMENT_SCHEMA, plain=("segment_id",))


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
    pieces: pa.Table  # LABEL_ENCODED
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


def _unsafe_ids(episode_ids: pa.ChunkedArray, code: np.ndarray) -> np.ndarray:
    """Per label: its episode id is not in the store and breaks the id rule (ltdata/ids.py); the rule
    is applied once per distinct unknown id."""
    out = np.zeros(code.size, bool)
    unknown = np.flatnonzero(code < 0)
    if unknown.size:
        enc = episode_ids.take(pa.array(unknown)).combine_chunks().dictionary_encode()
        bad = np.array([v is not None and id_problem(v) is not None for v in enc.dictionary.to_pylist()] + [False])
        out[unknown] = bad[enc.indices.fill_null(-1).to_numpy()]
    return out


def _range_problem(start: float, end: float, limit: float, is_frame: bool) -> str:
    unit = "frame" if is_frame else "s"
    if not (np.isfinite(start) and np.isfinite(end)):
        return f"start {start:g} / end {end:g}: not a number (empty, NaN or inf)"
    if max(abs(start), abs(end)) > limit:
        return f"start {start:g} / end {end:g} ({unit}) is beyond +-{limit:g} {unit}: not a time on a collect video"
    return f"end {end:g} <= start {start:g}"


def _capture_range(timelines: Timelines, e: np.ndarray, is_frame: np.ndarray, f0: np.ndarray, f1: np.ndarray,
                   s_ns: np.ndarray, e_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Capture times of each label's first and last frame (frames given, or the frames shown at
    the video times), looked up in episode order: the searches then walk the index in order."""
    o = np.argsort(e, kind="stable")
    eo, fr = e[o], is_frame[o]
    out = []
    for frame, t in ((f0, s_ns), (f1, e_ns)):
        shown = np.where(fr, frame[o], timelines.frame_at(eo, t[o]))
        c = np.empty_like(t)
        c[o] = timelines.capture_of_frame(eo, shown)
        out.append(c)
    return out[0], out[1]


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
    raw_text, text = clean_encoded(labels.column("instruction_raw"), nfkc=config.nfkc, lowercase=config.lowercase)
    text_code = text.indices.fill_null(-1).to_numpy()  # null text: -1 -> the appended 0 below
    empty = np.append(pc.utf8_length(text.dictionary).to_numpy(), 0)[text_code] == 0
    text_bytes = np.append(pc.binary_length(text.dictionary).to_numpy(), 0)[text_code]
    v = _Verdicts(n)
    bad_ids = _unsafe_ids(labels.column("episode_id"), code)
    v.mark(bad_ids, Reason.INVALID_ID, lambda i: f"episode_id {id_problem(labels.column('episode_id')[i].as_py())}")
    v.mark(code < 0, Reason.UNKNOWN_EPISODE, lambda i: f"episode {labels.column('episode_id')[i].as_py()!r} is not in the store")
    v.mark(no_unit, Reason.BAD_TIME_UNIT, lambda i: "unit is not one of s|frame")
    limit = np.where(is_frame, MAX_LABEL_FRAME, MAX_LABEL_TIME_S)
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(start) & np.isfinite(end)
        huge = finite & ((np.abs(start) > limit) | (np.abs(end) > limit))
        v.mark(~finite | huge | ~(end > start), Reason.BAD_RANGE,
               lambda i: _range_problem(start[i], end[i], limit[i], is_frame[i]))
    v.mark(empty, Reason.EMPTY_TEXT, lambda i: f"instruction {labels.column('instruction_raw')[i].as_py()!r} is empty after cleaning")
    v.mark(text_bytes > config.max_instruction_bytes, Reason.TEXT_TOO_LONG,
           lambda i: f"instruction is {text_bytes[i]} UTF-8 bytes after cleaning (labels.max_instruction_bytes "
                     f"{config.max_instruction_bytes}: the Language-Table instruction field)")

    e = np.where(code >= 0, code, 0)
    tol_ns = int(round(config.clip_tolerance_s * NS_PER_S))
    frame_ns = timelines.frame_ns[e]
    last_frame = timelines.n_frames[e] - 1
    # Rejected labels compute on 0 from here on; the others are bounded times, so nanoseconds fit int64.
    start_v, end_v = np.where(v.ok, start, 0.0), np.where(v.ok, end, 0.0)
    # Overhang beyond the video, in ns, then the frames shown at start and end.
    s_ns = np.rint(start_v * NS_PER_S).astype(np.int64)
    e_ns = np.rint(end_v * NS_PER_S).astype(np.int64)
    f0 = np.rint(start_v).astype(np.int64)
    f1 = np.rint(end_v).astype(np.int64)
    over_lo = np.where(is_frame, np.maximum(0, -f0) * frame_ns, np.maximum(0, -s_ns))
    over_hi = np.where(is_frame, np.maximum(0, f1 - last_frame) * frame_ns,
                       np.maximum(0, e_ns - (timelines.video_end_ns[e] + frame_ns)))
    v.mark((over_lo > tol_ns) | (over_hi > tol_ns), Reason.OUTSIDE_EPISODE,
           lambda i: f"{max(over_lo[i], over_hi[i]) / 1e9:.3f} s outside the video (tolerance {config.clip_tolerance_s:g} s)")
    cs, ce = _capture_range(timelines, e, is_frame, np.clip(f0, 0, last_frame), np.clip(f1, 0, last_frame), s_ns, e_ns)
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
    rows = li[accepted]
    take = pa.array(rows)

    def encoded(name: str) -> pa.DictionaryArray:
        return labels.column(name).combine_chunks().dictionary_encode().take(take)

    cols = {
        "episode_id": pa.DictionaryArray.from_arrays(pa.array(code[rows].astype(np.int32)), ids),
        "run": pa.array(runs.run[ri[accepted]].astype(np.int64)),
        "first_step": pa.array(k0[accepted].astype(np.int64)),
        "last_step": pa.array(k1[accepted].astype(np.int64)),
        "n_steps": pa.array((k1 - k0 + 1)[accepted].astype(np.int64)),
        "start_ns": pa.array(r_start[accepted] + k0[accepted] * period),
        "end_ns": pa.array(r_start[accepted] + k1[accepted] * period),
        "instruction_raw": raw_text.take(take),
        "instruction": text.take(take),
        "annotator": encoded("annotator"),
        "label_id": encoded("label_id"),
        "source_file": encoded("source_file"),
        "source_row": pa.array(labels.column("source_row").to_numpy()[rows]),
    }
    return Mapped(pa.table(cols, schema=LABEL_ENCODED), rejects, split)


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


def _codes(values: pa.Array | pa.ChunkedArray) -> tuple[np.ndarray, pa.DictionaryArray]:
    """Each value's rank among the distinct values in Arrow's (byte) sort order, and the values as
    one dictionary array (a dictionary that repeats a value still gives both rows one rank)."""
    arr = values.combine_chunks() if isinstance(values, pa.ChunkedArray) else values
    enc = arr if pa.types.is_dictionary(arr.type) else arr.dictionary_encode()
    distinct = enc.dictionary.dictionary_encode()
    rank = np.empty(len(distinct.dictionary), np.int64)
    rank[pc.sort_indices(distinct.dictionary).to_numpy()] = np.arange(len(distinct.dictionary))
    return rank[distinct.indices.to_numpy()][enc.indices.to_numpy()], enc


def _packed(keys: list[np.ndarray]) -> list[np.ndarray]:
    """Non-negative integer keys packed into as few int64 keys as fit, same lexicographic order."""
    out: list[np.ndarray] = []
    used = 63
    for k in keys:
        bits = max(int(k.max(initial=0)).bit_length(), 1)
        if used + bits > 63:
            out.append(k.astype(np.int64))
            used = bits
        else:
            out[-1] = (out[-1] << bits) | k
            used += bits
    return out


def _lexsort(keys: list[np.ndarray]) -> np.ndarray:
    """Stable order by keys, the first most significant (np.lexsort wants them the other way)."""
    return np.lexsort(tuple(reversed(keys))) if len(keys) > 1 else np.argsort(keys[0], kind="stable")


def _piece_order(pieces: pa.Table) -> list[np.ndarray]:
    """The (source file, source row, run) order key of label pieces, packed."""
    src, _ = _codes(pieces.column("source_file"))
    return _packed([src, pieces.column("source_row").to_numpy(), pieces.column("run").to_numpy()])


def sort_pieces(pieces: pa.Table) -> pa.Table:
    """Pieces in (source file, source row, run) order (a no-op when they already are)."""
    keys = _piece_order(pieces)
    if len(keys) == 1 and np.all(keys[0][1:] >= keys[0][:-1]):
        return pieces
    return pieces.take(pa.array(_lexsort(keys)))


def merge_encoded(pieces: pa.Table) -> pa.Table:
    """Exact duplicates (episode, run, step range, cleaned text) -> one row with their count.

    The kept row is the first in (source file, source row) order, so the result does not depend
    on the order files were joined in. Rows come out sorted by episode, run, steps and text. All
    keys are integer codes (string columns ranked once per distinct value), sorted by numpy; the
    result (SEGMENT_ENCODED) keeps the strings dictionary-encoded, so no string is copied.
    """
    if pieces.num_rows == 0:
        return SEGMENT_ENCODED.empty_table()
    pieces = pieces.combine_chunks()  # one chunk per column, dictionaries unified
    episode, episode_enc = _codes(pieces.column("episode_id"))
    text, text_enc = _codes(pieces.column("instruction"))
    group = _packed([episode, *(pieces.column(c).to_numpy() for c in ("run", "first_step", "last_step")), text])
    order = _lexsort(group + _piece_order(pieces))
    change = np.zeros(order.size, bool)
    change[0] = True
    for k in group:
        sk = k[order]
        change[1:] |= sk[1:] != sk[:-1]
    starts = np.flatnonzero(change)
    kept = pa.array(order[starts])
    out = pieces.take(kept)
    hashes = pc.take(_text_hashes(text_enc.dictionary), text_enc.indices.take(kept))
    episode_ids = pc.take(episode_enc.dictionary, episode_enc.indices.take(kept))
    seg_id = pc.binary_join_element_wise(
        episode_ids, pc.cast(out.column("run"), pa.string()),
        pc.binary_join_element_wise(pc.cast(out.column("first_step"), pa.string()), pc.cast(out.column("last_step"), pa.string()), "-"),
        hashes, "/")
    out = out.append_column("segment_id", seg_id).append_column("count", pa.array(np.diff(np.append(starts, order.size))))
    return out.select(SEGMENT_ENCODED.names).cast(SEGMENT_ENCODED)


def merge_segments(pieces: pa.Table) -> pa.Table:
    """``merge_encoded`` as a plain SEGMENT_SCHEMA table (strings materialized)."""
    return merge_encoded(pieces).cast(SEGMENT_SCHEMA)


def write_table(path: Path, table: pa.Table) -> None:
    """Atomic Parquet write, cheap for these tables: dictionary pages straight from the encoded
    columns, no compression, statistics only on the integer columns, no Arrow schema (so the
    file reads back with plain string columns)."""
    encoded = [f.name for f in table.schema if pa.types.is_dictionary(f.type)]
    numeric = [f.name for f in table.schema if pa.types.is_integer(f.type)]
    atomic_write_parquet(path, table, compression="none", use_dictionary=encoded, write_statistics=numeric, store_schema=False)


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
    src = table.column("source_file").chunk(0) if table.num_rows else pa.DictionaryArray.from_arrays(pa.array([], pa.int32()), pa.array([], pa.string()))
    wanted = pc.is_in(src.dictionary, pa.array(list(files), pa.string())).to_numpy(zero_copy_only=False)
    return table.filter(pa.array(wanted[src.indices.to_numpy()]))


def read_meta(store: Store) -> dict[str, Any]:
    path = store.root / META_FILE
    return json.loads(path.read_text()) if path.exists() else {}


def _options_fingerprint(store: Store, episodes: pa.Table, config: LabelsConfig) -> str:
    eps = episodes.select(["episode_id", "fingerprint"]).sort_by("episode_id").combine_chunks()
    lines = pc.binary_join_element_wise(eps.column(0), eps.column(1), ":").combine_chunks()
    joined = pc.binary_join(pa.ListArray.from_arrays(pa.array([0, len(lines)], pa.int32()), lines), "\n")[0].as_py()
    ep_hash = hashlib.sha256((joined or "").encode())  # "\n".join(f"{episode}:{fingerprint}")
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
    """Join label files into the store's segments table (adding to earlier batches unless `replace`).

    Holds the store's lock for the whole join (ingest takes the same one): a second writer is refused."""
    store = Store.open(store_path)
    _check_config(config)
    with exclusive_lock(store.root, "store"):
        return _join(store, label_paths, config, strict, replace, progress)


def _check_config(config: LabelsConfig) -> None:
    if config.gap_policy not in ("split", "reject"):
        raise LtdataError(f"labels.gap_policy {config.gap_policy!r}: use split or reject")
    if config.time_unit and config.time_unit not in ("s", "frame"):
        raise LtdataError(f"labels.time_unit {config.time_unit!r}: use s or frame")
    if config.min_steps < 1:
        raise LtdataError(f"labels.min_steps {config.min_steps}: a demonstration needs at least one full step")
    if config.max_instruction_bytes < 1:
        raise LtdataError(f"labels.max_instruction_bytes {config.max_instruction_bytes}: must be at least 1")
    if not np.isfinite(config.clip_tolerance_s) or config.clip_tolerance_s < 0:
        raise LtdataError(f"labels.clip_tolerance_s {config.clip_tolerance_s}: must be a finite number >= 0")


def _join(store: Store, label_paths: list[str | Path], config: LabelsConfig, strict: bool, replace: bool,
          progress: Callable[[str, int], None] | None) -> RelabelReport:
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
    todo = sorted(f for f in wanted if not (same_options and previous.get(f, {}).get("hash") == hashes[f]))
    kept_files = {f: previous[f] for f in previous if f not in todo and same_options}

    if not todo and same_options and (store.root / SEGMENTS_FILE).exists():  # nothing new: leave the store as it is
        kept_rejects = [r for r in store.rejects(STAGE) if r.file in kept_files]
        n = pq.read_metadata(store.root / SEGMENTS_FILE).num_rows
        pieces_n = pq.read_metadata(store.root / LABELS_FILE).num_rows if (store.root / LABELS_FILE).exists() else n
        return RelabelReport(store.root, len(previous), len(wanted), 0, 0, n, pieces_n - n, 0, 0, kept_rejects)

    kept_pieces = _read_pieces(store.root / LABELS_FILE, kept_files) if kept_files else LABEL_ENCODED.empty_table()
    if kept_pieces is None:  # no usable earlier pieces (older layout, lost file): join those files again
        todo, kept_files, kept_pieces = sorted(set(todo) | set(kept_files)), {}, LABEL_ENCODED.empty_table()
        wanted.update({f: None for f in todo})
        hashes.update({f: (hash_file(Path(f)) if Path(f).is_file() else "missing") for f in todo if f not in hashes})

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
        new_pieces = LABEL_ENCODED.empty_table()
    if strict and rejects:
        raise StrictError(f"--strict: {rejects[0]}" + (f" (and {len(rejects) - 1} more)" if len(rejects) > 1 else ""))

    all_pieces = sort_pieces(pa.concat_tables([kept_pieces, new_pieces]).combine_chunks())
    segments = merge_encoded(all_pieces)
    old_rejects = [r for r in store.rejects(STAGE) if r.file in kept_files]
    all_rejects = old_rejects + rejects

    files_meta = dict(kept_files)
    by_file_rejects: dict[str, int] = {}
    for r in rejects:
        by_file_rejects[r.file] = by_file_rejects.get(r.file, 0) + 1
    per_file = new_pieces.column("source_file").combine_chunks()
    accepted_per_file = dict(zip(per_file.dictionary.to_pylist(), np.bincount(per_file.indices.to_numpy(), minlength=len(per_file.dictionary)).tolist()))
    for lf in files:
        f = str(lf.path)
        files_meta[f] = {"hash": hashes.get(f, "missing"), "labels": lf.labels.num_rows,
                         "accepted_pieces": int(accepted_per_file.get(f, 0)), "rejects": by_file_rejects.get(f, 0)}
    write_table(store.root / LABELS_FILE, all_pieces)
    write_table(store.root / SEGMENTS_FILE, segments)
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
