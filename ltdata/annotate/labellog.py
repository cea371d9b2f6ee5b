"""Annotators' labels on disk: an append-only log per episode, compacted into the native label file.

    STORE/annotations/<episode>.log.jsonl     every change, one JSON line each ("put" / "delete")
    STORE/annotations/<episode>.labels.csv    the labels now: episode_id, start_frame, end_frame,
                                              instruction, annotator, label_id, duration_s

The CSV is what ``ltdata relabel-join STORE STORE/annotations/*.labels.csv`` reads, unchanged
(frame columns: 0-based frame numbers of the primary camera's video; ``duration_s`` is extra and
ignored by the reader). The log is the truth, the CSV is derived from it:

- a change takes an exclusive ``flock`` on the episode's log (so several annotators, each running
  their own ``ltdata annotate`` on one store, never interleave), folds the whole log, checks the
  change against it (only the owner edits or deletes a label), appends one line with a single
  ``write`` and ``fsync``s it, then rewrites the CSV (temp file, fsync, rename) from the new fold;
- the log is never rewritten, so no compaction can lose a line; a line torn by a crash (no final
  newline) is ignored and the next append starts on a fresh line;
- ``compact`` rewrites a CSV that differs from its log's fold (a crash between the two writes),
  which every session does for the whole store when it starts.
"""

from __future__ import annotations

import csv
import fcntl
import io
import json
import os
import threading
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

from ..errors import InputError
from ..ids import check_id, safe_child
from ..store import Store

LOG_SUFFIX = ".log.jsonl"
LABELS_SUFFIX = ".labels.csv"
CSV_COLUMNS = ("episode_id", "start_frame", "end_frame", "instruction", "annotator", "label_id", "duration_s")


class LabelRefused(InputError):
    """A change the log does not allow (another annotator's label, an unknown label, a bad range)."""


@dataclass(frozen=True)
class Label:
    label_id: str
    episode_id: str
    annotator: str
    start_frame: int  # 0-based frame numbers of the primary camera's video, both inclusive
    end_frame: int
    instruction: str  # as typed; relabel-join cleans it
    duration_s: float  # video time from the start frame to the end frame
    updated: float  # unix time of the last change

    def to_dict(self) -> dict:
        return asdict(self)


def _fold(data: bytes, episode_id: str) -> tuple[dict[str, Label], int]:
    """The labels a log holds now (creation order) and how many complete lines were unreadable."""
    labels: dict[str, Label] = {}
    bad = 0
    complete = data[: data.rfind(b"\n") + 1]  # a fragment after the last newline is a torn write
    for raw in complete.splitlines():
        if not raw.strip():
            continue
        try:
            op = json.loads(raw)
            if op["op"] == "put":
                labels[op["label_id"]] = Label(op["label_id"], episode_id, op["annotator"], int(op["start_frame"]),
                                               int(op["end_frame"]), str(op["instruction"]), float(op["duration_s"]),
                                               float(op["at"]))
            elif op["op"] == "delete":
                labels.pop(op["label_id"], None)
            else:
                bad += 1
        except (ValueError, KeyError, TypeError):
            bad += 1
    return labels, bad


def _csv_bytes(labels: list[Label]) -> bytes:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for lb in labels:
        writer.writerow([lb.episode_id, lb.start_frame, lb.end_frame, lb.instruction, lb.annotator, lb.label_id,
                         f"{lb.duration_s:.6f}"])
    return buf.getvalue().encode("utf-8")


def _write_synced(path: Path, data: bytes) -> None:
    """Temp file, fsync, rename, fsync of the folder: the file is the old one or the new one, whole."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _read_all(fd: int) -> bytes:
    size = os.fstat(fd).st_size
    chunks, offset = [], 0
    while offset < size:
        chunk = os.pread(fd, size - offset, offset)
        if not chunk:
            break
        chunks.append(chunk)
        offset += len(chunk)
    return b"".join(chunks)


class LabelLog:
    """The labels of one store's episodes; safe across threads and processes (see the module docstring)."""

    def __init__(self, store_root: str | Path):
        self.root = Store(store_root).annotations_dir
        self._lock = threading.Lock()
        self._cache: dict[str, tuple[tuple[int, int], list[Label]]] = {}

    def log_path(self, episode_id: str) -> Path:
        return safe_child(self.root, check_id(episode_id, "episode id") + LOG_SUFFIX)

    def labels_path(self, episode_id: str) -> Path:
        return safe_child(self.root, check_id(episode_id, "episode id") + LABELS_SUFFIX)

    def label_files(self) -> list[Path]:
        return sorted(self.root.glob("*" + LABELS_SUFFIX)) if self.root.is_dir() else []

    def labels(self, episode_id: str) -> list[Label]:
        """The episode's labels now (read without the lock: a half-written last line is not counted)."""
        path = self.log_path(episode_id)
        try:
            st = path.stat()
        except FileNotFoundError:
            return []
        key = (st.st_size, st.st_mtime_ns)
        hit = self._cache.get(episode_id)
        if hit and hit[0] == key:
            return hit[1]
        labels = list(_fold(path.read_bytes(), episode_id)[0].values())
        self._cache[episode_id] = (key, labels)
        return labels

    def put(self, episode_id: str, annotator: str, start_frame: int, end_frame: int, instruction: str,
            duration_s: float, label_id: str | None = None) -> Label:
        """Add a label (``label_id`` None) or replace one of ``annotator``'s own."""
        check_id(annotator, "annotator")
        if not 0 <= start_frame < end_frame:
            raise LabelRefused(f"episode {episode_id}: a label needs 0 <= start frame < end frame "
                               f"(got {start_frame}..{end_frame})")
        op = {"op": "put", "label_id": label_id or f"{annotator}-{uuid.uuid4().hex[:12]}", "annotator": annotator,
              "start_frame": int(start_frame), "end_frame": int(end_frame), "instruction": str(instruction),
              "duration_s": round(float(duration_s), 6), "at": time.time()}
        return self._change(episode_id, op, must_exist=label_id is not None)[op["label_id"]]

    def delete(self, episode_id: str, annotator: str, label_id: str) -> None:
        self._change(episode_id, {"op": "delete", "label_id": label_id, "annotator": annotator, "at": time.time()},
                     must_exist=True)

    def _change(self, episode_id: str, op: dict, must_exist: bool) -> dict[str, Label]:
        path = self.log_path(episode_id)
        path.parent.mkdir(parents=True, exist_ok=True)
        with self._lock:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_APPEND, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                data = _read_all(fd)
                labels, _ = _fold(data, episode_id)
                old = labels.get(op["label_id"])
                if must_exist and old is None:
                    raise LabelRefused(f"episode {episode_id}: no label {op['label_id']!r} (deleted meanwhile?)")
                if old is not None and old.annotator != op["annotator"]:
                    raise LabelRefused(f"episode {episode_id}: label {op['label_id']!r} belongs to {old.annotator!r}; "
                                       f"{op['annotator']!r} may only change their own labels")
                line = (json.dumps(op, ensure_ascii=False, sort_keys=True) + "\n").encode("utf-8")
                if data and not data.endswith(b"\n"):
                    line = b"\n" + line  # close a line torn by a crash; it stays unreadable, ours does not
                os.write(fd, line)
                os.fsync(fd)
                labels, _ = _fold(data + line, episode_id)
                _write_synced(self.labels_path(episode_id), _csv_bytes(list(labels.values())))
                return labels
            finally:
                os.close(fd)  # releases the flock

    def compact(self, episode_id: str) -> bool:
        """Rewrite the episode's label file when it differs from its log's fold; True if it did."""
        path = self.log_path(episode_id)
        if not path.exists():
            return False
        with self._lock:
            fd = os.open(path, os.O_RDONLY)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                st = os.fstat(fd)
                labels = list(_fold(_read_all(fd), episode_id)[0].values())
                self._cache[episode_id] = ((st.st_size, st.st_mtime_ns), labels)  # the list reads no log again
                want = _csv_bytes(labels)
                out = self.labels_path(episode_id)
                if out.exists() and out.read_bytes() == want:
                    return False
                _write_synced(out, want)
                return True
            finally:
                os.close(fd)

    def compact_all(self) -> int:
        """`compact` every episode whose label file may be stale: missing, empty (never valid: the header is
        always there) or older than its log (a change writes its CSV, fsynced, after its log line). The
        number rewritten. Every log is folded on the way (the others into the cache), so the episode
        list's first request reads no log."""
        if not self.root.is_dir():
            return 0
        done = 0
        for log in sorted(self.root.glob("*" + LOG_SUFFIX)):
            eid = log.name[: -len(LOG_SUFFIX)]
            try:
                out = self.labels_path(eid).stat()
                stale = out.st_size == 0 or out.st_mtime_ns < log.stat().st_mtime_ns
            except FileNotFoundError:
                stale = True
            if stale:
                done += self.compact(eid)
            else:
                self.labels(eid)
        return done
