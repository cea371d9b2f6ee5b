"""The primary camera's timeline, compactly: video time / frame number -> capture time.

A 10-minute episode has ~18k frames; at the paper's 16k episodes the frame tables hold ~300M rows,
far too many to read on every relabel-join. Both columns a label needs (video time and capture
time) are straight lines in the frame number between drops, so each episode is stored as a few
linear pieces: a piece breaks wherever a frame-to-frame step is irregular (a drop, a VFR step),
and a piece whose line misses any frame by more than ``TOLERANCE_NS`` is stored frame by frame.
Ingest writes each episode's pieces beside its frame table (``write_episode_timeline``, in its
workers); the index gathers them (or builds them from the frame table where there are none) once
per episode and caches them in the store, keyed by the episode fingerprint, so later label batches
only read (memory-map) the cache.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..progress import Progress, report
from ..store import EPISODE_TIMELINE, LABEL_INDEX_FILE, EpisodeFiles, Store, atomic_write_json, atomic_write_parquet

__all__ = ["EPISODE_TIMELINE", "INDEX_FILE", "PIECE_SCHEMA", "Timelines", "episode_pieces", "load_index", "pieces",
           "timeline_table", "write_episode_timeline", "write_index"]

TOLERANCE_NS = 1_000  # every frame's time is reproduced within 1 us
INDEX_FILE = LABEL_INDEX_FILE  # the store's path of the cached index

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
        kinds = (("first_frame", np.int64), ("n_frames", np.int64), ("capture0_ns", np.int64),
                 ("capture_step_ns", np.float64), ("video0_ns", np.int64), ("video_step_ns", np.float64))
        return {k: np.zeros(0, t) for k, t in kinds}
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


def timeline_table(episode_id: str, frames: pa.Table, fp: str) -> pa.Table:
    """One episode's pieces (PIECE_SCHEMA) from its primary camera's frame table."""
    capture = frames.column("capture_ns").to_numpy().astype(np.int64)
    video = np.rint(frames.column("video_time_s").to_numpy() * 1e9).astype(np.int64)
    p = pieces(capture, video)
    n = p["first_frame"].size
    cols = {"episode_id": pa.array([episode_id] * n, pa.string()), "fingerprint": pa.array([fp] * n, pa.string())}
    cols.update({k: pa.array(v) for k, v in p.items()})
    return pa.table(cols, schema=PIECE_SCHEMA)


def write_episode_timeline(files: EpisodeFiles, episode_id: str, frames: pa.Table, fp: str) -> None:
    """Called by ingest while it writes an episode: its pieces, so relabel-join's index build reads
    this small file instead of the frame table (the cost is paid once, in ingest's workers)."""
    atomic_write_parquet(files.timeline, timeline_table(episode_id, frames, fp))


def episode_pieces(store: Store, episode_id: str, camera: str, fp: str) -> pa.Table:
    """The episode's pieces: from the file ingest wrote when it is for this fingerprint, else from the frames."""
    written = store.episode_files(episode_id).timeline
    if written.exists():
        table = pq.read_table(written, use_threads=False)
        same = table.schema.equals(PIECE_SCHEMA) and table.num_rows
        if same and pc.all(pc.equal(table.column("fingerprint"), fp)).as_py():
            return table
    return timeline_table(episode_id, store.frames(episode_id, camera).select(["video_time_s", "capture_ns"]), fp)


def write_index(path: Path, index: pa.Table) -> None:
    """The index as read fastest: numeric columns plain and uncompressed (memory-mapped on read)."""
    atomic_write_parquet(path, index, compression="none", use_dictionary=["episode_id", "fingerprint"],
                         write_statistics=["episode_id", "first_frame"])


def load_index(store: Store, episodes: pa.Table, progress: Progress | None = None) -> tuple[pa.Table, np.ndarray, int]:
    """Timeline pieces of every episode, (re)building the cache for new or changed episodes.

    Returns the pieces (sorted by episode id, then first frame; numeric columns only), the number
    of pieces per episode in sorted-id order, and how many episodes were (re)built. The sidecar
    ``timelines.json`` holds the episodes, their fingerprints and piece counts (three lists in
    sorted-id order), so an up-to-date cache is read as is.
    """
    path = store.label_index_path
    side = path.with_suffix(".json")
    eps = episodes.select(["episode_id", "fingerprint", "primary_camera"]).sort_by("episode_id")
    order, fps = eps.column("episode_id").to_pylist(), eps.column("fingerprint").to_pylist()
    have = json.loads(side.read_text()) if path.exists() and side.exists() else {}
    have = have if isinstance(have, dict) else {}
    numeric = [f.name for f in PIECE_SCHEMA if f.name not in ("episode_id", "fingerprint")]
    if have.get("episodes") == order and have.get("fingerprints") == fps:  # memory-mapped: columns used in place
        cached = pq.read_table(path, columns=numeric, use_threads=False, memory_map=True)
        return cached, np.array(have["pieces"], np.int64), 0
    had = dict(zip(have.get("episodes", []), have.get("fingerprints", [])))
    cameras = eps.column("primary_camera").to_pylist()
    stale = [(e, fp, cam) for e, fp, cam in zip(order, fps, cameras) if had.get(e) != fp]
    stale_ids = {e for e, _, _ in stale}
    keep = pa.array([e for e in order if e in had and e not in stale_ids], pa.string())
    cached = pq.read_table(path, use_threads=False) if len(keep) else PIECE_SCHEMA.empty_table()
    parts = [cached.filter(pc.is_in(cached.column("episode_id"), keep))] if cached.num_rows else []
    for eid, fp, cam in stale:
        parts.append(episode_pieces(store, eid, cam, fp))
        report(progress, "index", 1)
    index = pa.concat_tables(parts or [PIECE_SCHEMA.empty_table()])
    index = index.sort_by([("episode_id", "ascending"), ("first_frame", "ascending")])
    codes = pc.index_in(index.column("episode_id"), pa.array(order, pa.string())).to_numpy(zero_copy_only=False)
    counts = (np.bincount(codes.astype(np.int64), minlength=len(order)) if index.num_rows
              else np.zeros(len(order), np.int64))
    write_index(path, index)
    atomic_write_json(side, {"episodes": order, "fingerprints": fps, "pieces": counts.tolist()})
    return index.select(numeric), counts, len(stale)


@dataclass
class Timelines:
    """Vectorized lookups over the pieces of many episodes (episode codes index `episode_ids`).

    Lookups take episode codes and values as arrays; they are fastest with the queries grouped by
    episode (the searches then walk the keys in order)."""

    episode_ids: list[str]
    first_frame: np.ndarray
    piece_frames: np.ndarray
    capture0: np.ndarray
    capture_step: np.ndarray
    video0: np.ndarray
    video_step: np.ndarray
    n_frames: np.ndarray  # per episode
    video_end_ns: np.ndarray  # per episode: video time of the last frame
    frame_ns: np.ndarray  # per episode: typical frame period on the video timeline
    frame_offset: np.ndarray  # per episode: frames of all earlier episodes (global frame numbers)
    frame_key: np.ndarray  # per piece: its first frame, global
    video_offset: np.ndarray  # per episode: one global video timeline, episodes one after another
    video_key: np.ndarray  # per piece: its first frame's time on that global timeline

    @classmethod
    def from_index(cls, index: pa.Table, counts: np.ndarray, episode_ids: list[str]) -> Timelines:
        """`counts`: pieces per episode, episodes in index order (sorted ids, like `episode_ids`)."""
        ff = index.column("first_frame").to_numpy()
        nf = index.column("n_frames").to_numpy()
        v0 = index.column("video0_ns").to_numpy()
        vs = index.column("video_step_ns").to_numpy()
        n_eps = len(episode_ids)
        piece_start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        last = piece_start + counts - 1
        has = counts > 0
        n_frames = np.zeros(n_eps, np.int64)
        video_end = np.zeros(n_eps, np.int64)
        n_frames[has] = ff[last[has]] + nf[last[has]]
        video_end[has] = v0[last[has]] + np.rint((nf[last[has]] - 1) * vs[last[has]]).astype(np.int64)
        frame_ns = np.where(n_frames > 1, video_end / np.maximum(n_frames - 1, 1), 1e9 / 30)
        frame_offset = np.concatenate([[0], np.cumsum(n_frames)[:-1]])
        video_offset = np.concatenate([[0], np.cumsum(video_end + 1)[:-1]])
        episode_of_piece = np.repeat(np.arange(n_eps), counts)
        c0, cstep = index.column("capture0_ns").to_numpy(), index.column("capture_step_ns").to_numpy()
        return cls(episode_ids, ff, nf, c0, cstep, v0, vs,
                   n_frames, video_end, frame_ns, frame_offset, ff + frame_offset[episode_of_piece],
                   video_offset, v0 + video_offset[episode_of_piece])

    def capture_of_frame(self, ep: np.ndarray, frame: np.ndarray) -> np.ndarray:
        """Capture time (ns) of frame numbers (already clamped to the episode's frames)."""
        i = np.searchsorted(self.frame_key, frame + self.frame_offset[ep], side="right") - 1
        return self.capture0[i] + np.rint((frame - self.first_frame[i]) * self.capture_step[i]).astype(np.int64)

    def frame_at(self, ep: np.ndarray, video_ns: np.ndarray, slack_ns: int = 2 * TOLERANCE_NS) -> np.ndarray:
        """The frame shown at each video time (the last frame whose time is <= t), times clamped."""
        t = np.clip(video_ns + slack_ns, 0, self.video_end_ns[ep])
        i = np.searchsorted(self.video_key, t + self.video_offset[ep], side="right") - 1
        step = self.video_step[i]
        k = np.where(step > 0, np.floor((t - self.video0[i]) / np.where(step > 0, step, 1.0)), 0).astype(np.int64)
        return np.minimum(self.first_frame[i] + k, self.first_frame[i] + self.piece_frames[i] - 1)
