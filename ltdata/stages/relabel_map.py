"""relabel-join's mapping, for a whole batch of labels at once with numpy/Arrow: video time or frame
number -> frame on the primary camera's timeline -> its capture time -> the control steps it fully
contains. Every label is accepted (maybe split at run gaps) or rejected by the first rule it fails;
the rules, in order, and their reject codes are in docs/labels.md.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..config import LabelsConfig
from ..errors import InputError
from ..ids import id_problem
from ..labels.input import STAGE
from ..labels.text import clean_encoded
from ..labels.timeline import Timelines
from ..schema import NS_PER_S, Reason, Reject
from ..store import RUNS_FILE
from .relabel_segments import LABEL_ENCODED

__all__ = ["MAX_LABEL_FRAME", "MAX_LABEL_TIME_S", "Mapped", "Runs", "map_labels"]

# Label times beyond these are no time on a collect video (11.6 days, a billion frames): bad_range. They
# also bound every later step, so nanosecond times stay far inside int64.
MAX_LABEL_TIME_S = 1e6
MAX_LABEL_FRAME = 1e9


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
            at = int(codes[order][bad[0]])
            raise InputError(f"{RUNS_FILE}: run {int(run[order][bad[0]])} of episode {episode_ids[at]} "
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
        return [Reject(STAGE, f, _record(r, lid), self.codes[self.reason[i]].value,
                       self.messages[self.reason[i]][0](i)) for i, f, r, lid in zip(bad.tolist(), files, rows, ids)]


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


@dataclass
class _Batch:
    """A label batch as arrays: episode code (-1: not in the store), times, unit and cleaned text."""

    labels: pa.Table
    ids: pa.Array  # the store's episode ids, sorted
    code: np.ndarray
    start: np.ndarray
    end: np.ndarray
    is_frame: np.ndarray
    raw_text: pa.DictionaryArray
    text: pa.DictionaryArray

    @classmethod
    def read(cls, labels: pa.Table, episode_ids: list[str], config: LabelsConfig) -> _Batch:
        ids = pa.array(episode_ids, pa.string())
        code = pc.index_in(labels.column("episode_id"), ids).fill_null(-1).to_numpy()
        start = labels.column("start").to_numpy(zero_copy_only=False)
        end = labels.column("end").to_numpy(zero_copy_only=False)
        is_frame = pc.fill_null(pc.equal(labels.column("unit"), "frame"), False).to_numpy(zero_copy_only=False)
        raw_text, text = clean_encoded(labels.column("instruction_raw"), nfkc=config.nfkc, lowercase=config.lowercase)
        return cls(labels, ids, code, start, end, is_frame, raw_text, text)

    def value(self, name: str, i: int):
        return self.labels.column(name)[i].as_py()


@dataclass
class _Pieces:
    """Every (label, run of its episode) pair and the full steps k0..k1 of that run inside the label."""

    li: np.ndarray  # label of each pair
    ri: np.ndarray  # run of each pair
    k0: np.ndarray
    k1: np.ndarray
    full: np.ndarray  # at least one full step
    long_enough: np.ndarray  # at least min_steps full steps


def map_labels(labels: pa.Table, episode_ids: list[str], timelines: Timelines, runs: Runs,
               config: LabelsConfig) -> Mapped:
    """Map a batch of raw labels to step ranges; every label is accepted (maybe split) or rejected."""
    b = _Batch.read(labels, episode_ids, config)
    v = _Verdicts(labels.num_rows)
    _check_fields(b, v, config)
    cs, ce = _check_times(b, v, timelines, runs, config)
    p = _pieces(b, v, runs, cs, ce, config)
    rejects = v.rejects(labels) + _short_piece_rejects(b, v, p, runs, config)
    split = int(np.count_nonzero(v.ok & (np.bincount(p.li[p.full], minlength=labels.num_rows) > 1)))
    return Mapped(_piece_table(b, v, p, runs), rejects, split)


def _check_fields(b: _Batch, v: _Verdicts, config: LabelsConfig) -> None:
    """The rules on a label's own fields: episode id, unit, time range, cleaned text."""
    text_code = b.text.indices.fill_null(-1).to_numpy()  # null text: -1 -> the appended 0 below
    empty = np.append(pc.utf8_length(b.text.dictionary).to_numpy(), 0)[text_code] == 0
    text_bytes = np.append(pc.binary_length(b.text.dictionary).to_numpy(), 0)[text_code]
    bad_ids = _unsafe_ids(b.labels.column("episode_id"), b.code)
    v.mark(bad_ids, Reason.INVALID_ID, lambda i: f"episode_id {id_problem(b.value('episode_id', i))}")
    v.mark(b.code < 0, Reason.UNKNOWN_EPISODE, lambda i: f"episode {b.value('episode_id', i)!r} is not in the store")
    v.mark(pc.is_null(b.labels.column("unit")).to_numpy(zero_copy_only=False), Reason.BAD_TIME_UNIT,
           lambda i: "unit is not one of s|frame")
    start, end = b.start, b.end
    limit = np.where(b.is_frame, MAX_LABEL_FRAME, MAX_LABEL_TIME_S)
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(start) & np.isfinite(end)
        huge = finite & ((np.abs(start) > limit) | (np.abs(end) > limit))
        v.mark(~finite | huge | ~(end > start), Reason.BAD_RANGE,
               lambda i: _range_problem(start[i], end[i], limit[i], b.is_frame[i]))
    v.mark(empty, Reason.EMPTY_TEXT,
           lambda i: f"instruction {b.value('instruction_raw', i)!r} is empty after cleaning")
    v.mark(text_bytes > config.max_instruction_bytes, Reason.TEXT_TOO_LONG,
           lambda i: f"instruction is {text_bytes[i]} UTF-8 bytes after cleaning (labels.max_instruction_bytes "
                     f"{config.max_instruction_bytes}: the Language-Table instruction field)")


def _check_times(b: _Batch, v: _Verdicts, timelines: Timelines, runs: Runs,
                 config: LabelsConfig) -> tuple[np.ndarray, np.ndarray]:
    """The rules against the video and the synced steps; returns each label's capture range."""
    e = np.where(b.code >= 0, b.code, 0)
    is_frame = b.is_frame
    tol_ns = int(round(config.clip_tolerance_s * NS_PER_S))
    frame_ns = timelines.frame_ns[e]
    last_frame = timelines.n_frames[e] - 1
    # Rejected labels compute on 0 from here on; the others are bounded times, so nanoseconds fit int64.
    start_v, end_v = np.where(v.ok, b.start, 0.0), np.where(v.ok, b.end, 0.0)
    # Overhang beyond the video, in ns, then the frames shown at start and end.
    s_ns = np.rint(start_v * NS_PER_S).astype(np.int64)
    e_ns = np.rint(end_v * NS_PER_S).astype(np.int64)
    f0 = np.rint(start_v).astype(np.int64)
    f1 = np.rint(end_v).astype(np.int64)
    over_lo = np.where(is_frame, np.maximum(0, -f0) * frame_ns, np.maximum(0, -s_ns))
    over_hi = np.where(is_frame, np.maximum(0, f1 - last_frame) * frame_ns,
                       np.maximum(0, e_ns - (timelines.video_end_ns[e] + frame_ns)))
    v.mark((over_lo > tol_ns) | (over_hi > tol_ns), Reason.OUTSIDE_EPISODE,
           lambda i: f"{max(over_lo[i], over_hi[i]) / 1e9:.3f} s outside the video "
                     f"(tolerance {config.clip_tolerance_s:g} s)")
    cs, ce = _capture_range(timelines, e, is_frame, np.clip(f0, 0, last_frame), np.clip(f1, 0, last_frame), s_ns, e_ns)
    lo, hi = runs.synced_range()
    out_lo, out_hi = lo[e] - cs, ce - hi[e]
    v.mark((out_lo > tol_ns) | (out_hi > tol_ns) | (ce <= lo[e]) | (cs >= hi[e]), Reason.OUTSIDE_EPISODE,
           lambda i: f"capture range [{cs[i]}, {ce[i]}] ns is {max(out_lo[i], out_hi[i]) / 1e9:.3f} s outside the "
                     f"synced steps [{lo[e[i]]}, {hi[e[i]]}] ns (tolerance {config.clip_tolerance_s:g} s)")
    return cs, ce


def _pieces(b: _Batch, v: _Verdicts, runs: Runs, cs: np.ndarray, ce: np.ndarray, config: LabelsConfig) -> _Pieces:
    """The full steps of every run each label covers, and the rules on them (gaps, too short)."""
    n, period = b.labels.num_rows, runs.period_ns
    e = np.where(b.code >= 0, b.code, 0)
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
    v.mark(v.ok & (n_pieces == 0) & (n_touch == 0), Reason.SPANS_GAP,
           lambda i: "lies entirely in a gap between runs of synced steps")
    v.mark(v.ok & (n_pieces == 0), Reason.TOO_SHORT, lambda i: f"contains no full {period / 1e9:g} s step")
    if config.gap_policy == "reject":
        v.mark(v.ok & (n_pieces > 1), Reason.SPANS_GAP,
               lambda i: f"spans a gap between runs ({int(n_pieces[i])} runs); gap_policy = reject")
    v.mark(v.ok & (n_long == 0), Reason.TOO_SHORT,
           lambda i: f"{int(np.max(np.where(li == i, k1 - k0 + 1, 0)))} full step(s) < min_steps {config.min_steps}")
    return _Pieces(li, ri, k0, k1, full, long_enough)


def _short_piece_rejects(b: _Batch, v: _Verdicts, p: _Pieces, runs: Runs, config: LabelsConfig) -> list[Reject]:
    """Pieces of a split label that are too short: reported, the rest of the label is kept."""
    short = v.ok[p.li] & p.full & ~p.long_enough
    rejects = []
    for j in np.flatnonzero(short).tolist():
        i = int(p.li[j])
        record = _record(b.value("source_row", i), b.value("label_id", i)) + f" run {int(runs.run[p.ri[j]])}"
        rejects.append(Reject(STAGE, b.value("source_file", i), record, Reason.TOO_SHORT.value,
                              f"part after a gap has {int(p.k1[j] - p.k0[j] + 1)} step(s) < min_steps "
                              f"{config.min_steps}"))
    return rejects


def _piece_table(b: _Batch, v: _Verdicts, p: _Pieces, runs: Runs) -> pa.Table:
    """The accepted pieces as a LABEL_ENCODED table."""
    accepted = v.ok[p.li] & p.long_enough
    rows = p.li[accepted]
    take = pa.array(rows)
    r_start = runs.start_ns[p.ri]

    def encoded(name: str) -> pa.DictionaryArray:
        return b.labels.column(name).combine_chunks().dictionary_encode().take(take)

    cols = {
        "episode_id": pa.DictionaryArray.from_arrays(pa.array(b.code[rows].astype(np.int32)), b.ids),
        "run": pa.array(runs.run[p.ri[accepted]].astype(np.int64)),
        "first_step": pa.array(p.k0[accepted].astype(np.int64)),
        "last_step": pa.array(p.k1[accepted].astype(np.int64)),
        "n_steps": pa.array((p.k1 - p.k0 + 1)[accepted].astype(np.int64)),
        "start_ns": pa.array(r_start[accepted] + p.k0[accepted] * runs.period_ns),
        "end_ns": pa.array(r_start[accepted] + p.k1[accepted] * runs.period_ns),
        "instruction_raw": b.raw_text.take(take),
        "instruction": b.text.take(take),
        "annotator": encoded("annotator"),
        "label_id": encoded("label_id"),
        "source_file": encoded("source_file"),
        "source_row": pa.array(b.labels.column("source_row").to_numpy()[rows]),
    }
    return pa.table(cols, schema=LABEL_ENCODED)
