"""Realistic hindsight label files for the synthetic episodes of ``ltdata.sources.synthetic``.

Annotators mark the effector's moves (between the truth's waypoints) on the video timeline with
a short command; a medium-horizon label covers two or three moves, so labels overlap. Some text
is noisy the way real typing is (capitals, punctuation, unicode quotes, a missing space: the
"staryellow" typo the paper keeps), and a few labels are bad (unknown episode, reversed range,
no text, past the video's end) so the demo and the tests see every reject.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from ..sources.synthetic import Truth

BLOCKS = ("red moon", "red pentagon", "blue moon", "blue cube", "green cube", "green star", "yellow star",
          "yellow pentagon")
VERBS = ("push the", "move the", "slide the", "put the")
# Image directions (Language-Table convention): up = -x, left = -y.
DIRECTIONS = {(-1, 0): "up", (1, 0): "down", (0, -1): "left", (0, 1): "right",
              (-1, -1): "up and to the left", (-1, 1): "up and to the right", (1, -1): "down and to the left",
              (1, 1): "down and to the right"}


def _direction(delta: np.ndarray) -> str:
    ang = np.arctan2(delta[1], delta[0])
    octant = int(np.rint(ang / (np.pi / 4))) % 8
    step = [(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)][octant]
    return DIRECTIONS[step]


def _noisy(text: str, rng: np.random.Generator) -> str:
    r = rng.random()
    if r < 0.08:
        words = text.split(" ")
        i = int(rng.integers(0, len(words) - 1))
        return " ".join(words[:i] + [words[i] + words[i + 1]] + words[i + 2:])  # "staryellow"
    if r < 0.16:
        return text.capitalize() + rng.choice([".", "!", "!!", " ..."])
    if r < 0.22:
        words = text.split(" ")
        return " ".join(words[:2]) + " “" + " ".join(words[2:4]) + "” " + " ".join(words[4:])
    if r < 0.26:
        return "  " + text.replace(" ", "  ", 1) + ", please "
    return text


def _video_time(truth: Truth, t_s: np.ndarray, fps: float) -> np.ndarray:
    """Seconds on the video timeline (frame number / fps) at times t (seconds from the epoch)."""
    t_ns = truth.epoch_ns + np.asarray(t_s) * 1e9
    return np.searchsorted(truth.capture_ns, t_ns) / fps


def generate_labels(truths: dict[str, Truth], *, seed: int = 0, annotators: int = 2, fps: float = 30.0,
                    bad_share: float = 0.05) -> pa.Table:
    """Labels for every episode (native columns, seconds): short moves, medium spans, a few bad rows."""
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {k: [] for k in ("episode_id", "start_s", "end_s", "instruction", "annotator", "label_id")}

    def add(eid: str, s: float, e: float, text: str) -> None:
        rows["episode_id"].append(eid)
        rows["start_s"].append(round(float(s), 3))
        rows["end_s"].append(round(float(e), 3))
        rows["instruction"].append(text)
        rows["annotator"].append(f"annotator-{int(rng.integers(0, annotators))}")
        rows["label_id"].append(f"{eid}-{len(rows['label_id'])}")

    for eid, truth in truths.items():
        wt, wp = truth.waypoint_t, truth.waypoints
        video_end = truth.capture_ns.size / fps
        moves = [i for i in range(wt.size - 1) if np.linalg.norm(wp[i + 1] - wp[i]) > 0.02]
        for i in moves:  # short horizon: one move
            s, e = _video_time(truth, np.array([wt[i], wt[i + 1]]), fps)
            if e - s < 0.5 or e > video_end:
                continue
            text = f"{rng.choice(VERBS)} {rng.choice(BLOCKS)} {_direction(wp[i + 1] - wp[i])}"
            add(eid, s, e, _noisy(text, rng))
        for j in range(0, len(moves) - 1, 2):  # medium horizon: two or three moves, overlapping the short ones
            a, b = moves[j], moves[min(j + int(rng.integers(1, 3)), len(moves) - 1)]
            s, e = _video_time(truth, np.array([wt[a], wt[b + 1]]), fps)
            if e > video_end or e - s < 0.5:
                continue
            text = f"{rng.choice(VERBS)} {rng.choice(BLOCKS)} {_direction(wp[b + 1] - wp[a])} and then stop"
            add(eid, s, e, _noisy(text, rng))
        if rows["episode_id"] and (rng.random() < 0.5 or eid == next(iter(truths))):  # marked twice: a duplicate
            add(eid, rows["start_s"][-1], rows["end_s"][-1], rows["instruction"][-1])
    n_bad = max(4, int(bad_share * len(rows["episode_id"])))
    eids = list(truths)
    for k in range(n_bad):
        eid = eids[k % len(eids)]
        kind = k % 4
        if kind == 0:
            add("no-such-episode", 1.0, 3.0, "push the red moon up")
        elif kind == 1:
            add(eid, 4.0, 2.5, "move the blue cube left")
        elif kind == 2:
            add(eid, 1.0, 3.0, "?!")
        else:
            add(eid, 2.0, truths[eid].capture_ns.size / fps + 30.0, "slide the green star down")
    return pa.table(rows)


def write_labels(path: str | Path, table: pa.Table) -> Path:
    """Write a label table as CSV, JSON Lines or Parquet (by the file's suffix)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        pq.write_table(table, path)
    elif path.suffix == ".jsonl":
        import json

        path.write_text("".join(json.dumps(r, ensure_ascii=False) + "\n" for r in table.to_pylist()), encoding="utf-8")
    else:
        import pyarrow.csv as pcsv

        pcsv.write_csv(table, path)
    return path
