"""The primary camera's timeline, compactly: video time / frame number -> capture time.

A 10-minute episode has ~18k frames; at the paper's 16k episodes the frame tables hold ~300M rows,
far too many to read on every relabel-join. Both columns a label needs (video time and capture
time) are straight lines in the frame number between drops, so each episode is stored as a few
linear pieces: a piece breaks wherever a frame-to-frame step is irregular (a drop, a VFR step),
and a piece whose line misses any frame by more than ``TOLERANCE_NS`` is stored frame by frame.
The index is built once per episode from its frame table and cached in the store, keyed by the
episode fingerprint, so later label batches only read the cache.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import json

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..store import Store, atomic_write_json, atomic_write_parquet

TOLERANCE_NS = 1_000  # every frame's time is reproduced within 1 us
INDEX_FILE = "label_index/timelines.parquet"

PIECE_SCHEMA = pa.schema([
    ("episode_id", pa.string()),
    ("fingerprint", pa.string()),  # of the episode the piece was built from
    ("first_frame", pa.int64()),
    ("n_frames", pa.int64()),
    ("capture0_ns", pa.int64()),
    ("capture_step_ns", pa.float64()),
    ("video0_ns", pa.int64()),
    ("video_step_ns", pa.float64()),
])


def _regular(d: np.ndarray) -> np.ndarray:
    """Steps close to the typical step (drops and VFR jumps are not)."""
    if d.size == 0:
        return np.zeros(0, bool)
    med = float(np.median(d))
    return np.abs(d - med) <= max(TOLERANCE_NS, 1e-3 * abs(med))


def pieces(capture_ns: np.ndarray, video_ns: np.ndarray) -> dict[str, np.ndarray]:
    """Linear pieces (first frame, length, start values, steps) covering every frame exactly once."""
    n = capture_ns.size
    if n == 0:
        return {k: np.zeros(0, t) for k, t in (("first_frame", np.int64), ("n_frames", np.int64), ("capture0_ns", np.int64),
                                                 ("capture_step_ns", np.float64), ("video0_ns", np.int64), ("video_step_ns", np.float64))}
    ok = _regular(np.diff(capture_ns)) & _regular(np.diff(video_ns))
    starts = np.concatenate([[0], np.flatnonzero(~ok) + 1])
    ends = np.concatenate([starts[1:], [n]]) - 1  # inclusive
    span = np.maximum(ends - starts, 1)
    cstep = (capture_ns[ends] - capture_ns[starts]) / span
    vstep = (video_ns[ends] - video_ns[starts]) / span
    piece = np.repeat(np.arange(starts.size), ends - starts + 1)
    k = np.arange(n) - starts[piece]
    cerr = np.abs(capture_ns[starts][piece] + np.rint(k * cstep[piece]) - capture_ns)
    verr = np.abs(video_ns[starts][piece] + np.rint(k * vstep[piece]) - video_ns)
    bad = np.zeros(starts.size, bool)
    np.logical_or.at(bad, piece, (cerr > TOLERANCE_NS) | (verr > TOLERANCE_NS))
    if bad.any():  # irregular stretches: one piece per frame (exact)
        single = bad[piece]
        starts = np.sort(np.concatenate([starts[~bad], np.flatnonzero(single)]))
        ends = np.concatenate([starts[1:], [n]]) - 1
        span = np.maximum(ends - starts, 1)
        cstep = np.where(ends > starts, (capture_ns[ends] - capture_ns[starts]) / span, 0.0)
        vstep = np.where(ends > starts, (video_ns[ends] - video_ns[starts]) / span, 0.0)
    return {"first_frame": starts.astype(np.int64), "n_frames": (ends - starts + 1).astype(np.int64),
            "capture0_ns": capture_ns[starts], "capture_step_ns": cstep.astype(np.float64),
            "video0_ns": video_ns[starts], "video_step_ns": vstep.astype(np.float64)}


def episode_pieces(store: Store, episode_id: str, camera: str, fp: str) -> pa.Table:
    frames = store.frames(episode_id, camera).select(["video_time_s", "capture_ns"])
    capture = frames.column("capture_ns").to_numpy().astype(np.int64)
    video = np.rint(frames.column("video_time_s").to_numpy() * 1e9).astype(np.int64)
    p = pieces(capture, video)
    n = p["first_frame"].size
    cols = {"episode_id": pa.array([episode_id] * n, pa.string()), "fingerprint": pa.array([fp] * n, pa.string())}
    cols.update({k: pa.array(v) for k, v in p.items()})
    return pa.table(cols, schema=PIECE_SCHEMA)


def load_index(store: Store, episodes: pa.Table, progress=None) -> tuple[pa.Table, np.ndarray, int]:
    """Timeline pieces of every episode, (re)building the cache for new or changed episodes.

    Returns the pieces (sorted by episode id, then first frame; numeric columns only), the number
    of pieces per episode in sorted-id order, and how many episodes were (re)built. The sidecar
    ``timelines.json`` lists (episode, fingerprint, pieces) so an up-to-date cache is read as is.
    """
    path = store.root / INDEX_FILE
    side = path.with_suffix(".json")
    want = dict(zip(episodes.column("episode_id").to_pylist(), episodes.column("fingerprint").to_pylist()))
    order = sorted(want)
    have: dict[str, tuple[str, int]] = {}
    if path.exists() and side.exists():
        have = {e: (fp, n) for e, fp, n in json.loads(side.read_text())}
    stale = [e for e in order if have.get(e, ("", 0))[0] != want[e]]
    numeric = [f.name for f in PIECE_SCHEMA if f.name not in ("episode_id", "fingerprint")]
    if not stale and len(have) == len(order):
        return pq.read_table(path, columns=numeric, use_threads=False), np.array([have[e][1] for e in order], np.int64), 0
    cached = pq.read_table(path, use_threads=False) if have else PIECE_SCHEMA.empty_table()
    keep = pa.array([e for e in order if e not in set(stale)], pa.string())
    parts = [cached.filter(pc.is_in(cached.column("episode_id"), keep))] if cached.num_rows else []
    primary = dict(zip(episodes.column("episode_id").to_pylist(), episodes.column("primary_camera").to_pylist()))
    for eid in stale:
        parts.append(episode_pieces(store, eid, primary[eid], want[eid]))
        if progress:
            progress(1)
    index = pa.concat_tables(parts or [PIECE_SCHEMA.empty_table()]).sort_by([("episode_id", "ascending"), ("first_frame", "ascending")])
    counts = pc.value_counts(index.column("episode_id").combine_chunks()) if index.num_rows else []
    n_of = {c["values"].as_py(): c["counts"].as_py() for c in counts}
    atomic_write_parquet(path, index)
    atomic_write_json(side, [[e, want[e], int(n_of.get(e, 0))] for e in order])
    return index.select(numeric), np.array([n_of.get(e, 0) for e in order], np.int64), len(stale)


@dataclass
class Timelines:
    """Vectorized lookups over the pieces of many episodes (episode codes index `episode_ids`)."""

    episode_ids: list[str]
    first_frame: np.ndarray
    piece_frames: np.ndarray
    capture0: np.ndarray
    capture_step: np.ndarray
    video0: np.ndarray
    video_step: np.ndarray
    piece_start: np.ndarray  # per episode: its first piece
    n_frames: np.ndarray  # per episode
    video_end_ns: np.ndarray  # per episode: video time of the last frame
    frame_ns: np.ndarray  # per episode: typical frame period on the video timeline

    @classmethod
    def from_index(cls, index: pa.Table, counts: np.ndarray, episode_ids: list[str]) -> Timelines:
        """`counts`: pieces per episode, episodes in index order (sorted ids, like `episode_ids`)."""
        ff = index.column("first_frame").to_numpy()
        nf = index.column("n_frames").to_numpy()
        v0 = index.column("video0_ns").to_numpy()
        vs = index.column("video_step_ns").to_numpy()
        n_eps = len(episode_ids)
        piece_start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        last = piece_start + counts - 1
        has = counts > 0
        n_frames = np.zeros(n_eps, np.int64)
        video_end = np.zeros(n_eps, np.int64)
        n_frames[has] = ff[last[has]] + nf[last[has]]
        video_end[has] = v0[last[has]] + np.rint((nf[last[has]] - 1) * vs[last[has]]).astype(np.int64)
        frame_ns = np.where(n_frames > 1, video_end / np.maximum(n_frames - 1, 1), 1e9 / 30)
        return cls(episode_ids, ff, nf, index.column("capture0_ns").to_numpy(), index.column("capture_step_ns").to_numpy(), v0, vs,
                   piece_start, n_frames, video_end, frame_ns)

    @staticmethod
    def _last_le(keys: np.ndarray, queries: np.ndarray) -> np.ndarray:
        """searchsorted(keys, queries, 'right') - 1, with the queries sorted first (cache-friendly)."""
        order = np.argsort(queries, kind="stable")
        out = np.empty(queries.size, np.int64)
        out[order] = np.searchsorted(keys, queries[order], side="right") - 1
        return out

    def _per_piece(self, per_episode: np.ndarray) -> np.ndarray:
        return np.repeat(per_episode, np.diff(np.append(self.piece_start, self.first_frame.size)))

    def capture_of_frame(self, ep: np.ndarray, frame: np.ndarray) -> np.ndarray:
        """Capture time (ns) of frame numbers (already clamped to the episode's frames)."""
        offset = np.concatenate([[0], np.cumsum(self.n_frames)[:-1]])
        gkey = self.first_frame + self._per_piece(offset)
        i = self._last_le(gkey, frame + offset[ep])
        return self.capture0[i] + np.rint((frame - self.first_frame[i]) * self.capture_step[i]).astype(np.int64)

    def frame_at(self, ep: np.ndarray, video_ns: np.ndarray, slack_ns: int = 2 * TOLERANCE_NS) -> np.ndarray:
        """The frame shown at each video time (the last frame whose time is <= t), times clamped."""
        offset = np.concatenate([[0], np.cumsum(self.video_end_ns + 1)[:-1]])
        gkey = self.video0 + self._per_piece(offset)
        t = np.clip(video_ns + slack_ns, 0, self.video_end_ns[ep])
        i = self._last_le(gkey, t + offset[ep])
        step = self.video_step[i]
        k = np.where(step > 0, np.floor((t - self.video0[i]) / np.where(step > 0, step, 1.0)), 0).astype(np.int64)
        return np.minimum(self.first_frame[i] + k, self.first_frame[i] + self.piece_frames[i] - 1)
