"""The ltdata store: synced episodes, runs, frame tables, segments, rejects and fingerprints.

Layout (documented in docs/store.md)::

    STORE/store.json                      format, version, control rate, pipeline, ltdata version
    STORE/episodes.parquet                one row per ingested episode (consolidated)
    STORE/runs.parquet                    one row per contiguous run of steps
    STORE/rejects.jsonl                   every stage's rejects (stage, file, record, reason, message)
    STORE/segments.parquet                labeled demonstrations (relabel-join)
    STORE/segments.json                   relabel-join sidecar: text cleaning, options, joined files
    STORE/segment_labels.parquet          every accepted label piece, before duplicates merge
    STORE/label_index/timelines.parquet   relabel-join's cache of every primary-camera timeline
    STORE/latency/<id>.json               cached latency estimates (ingest --camera-latency auto)
    STORE/ingest_log/<id>.json            per raw episode: ingest's merge record (resume + merge)
    STORE/annotations/                    ltdata annotate's label logs and seek proxies
    STORE/episodes/<id>/steps.parquet     synced steps
    STORE/episodes/<id>/frames.<camera>.parquet   every source frame of that camera
    STORE/episodes/<id>/timeline.parquet  the primary camera's timeline pieces (relabel-join reads them)
    STORE/episodes/<id>/episode.json      sources, latency, clock fit, counts, fingerprint
    STORE/episodes/<id>/sync_qa.png       offsets histogram (+ latency cross-correlation)

Every file is written atomically (temp file + rename); an episode directory appears whole or not
at all, so a crash never leaves a half episode that a re-run would trust. `Store` hands out every
one of these paths: stages ask it, they never spell a file name themselves.
"""

from __future__ import annotations

import functools
import inspect
import json
import re
import shutil
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import pyarrow as pa
import pyarrow.parquet as pq

from . import __version__
from .errors import InputError, LtdataError
from .files import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_parquet,
    ensure_output_dir,
    fingerprint,
    hash_file,
    new_tmp_dir,
    remove_leftover_dirs,
    replace_dir,
)
from .ids import safe_child
from .locks import exclusive_lock
from .schema import REJECT_FIELDS, STORE_FORMAT, STORE_VERSION, Reject

__all__ = ["FRAME_SCHEMA", "SEGMENT_SCHEMA", "EpisodeFiles", "FrameSource", "Store", "StoreInfo", "store_lock",
           "with_store_lock",
           # the crash-safe file helpers (ltdata.files), for the stages that write next to the store
           "atomic_write_bytes", "atomic_write_json", "atomic_write_parquet", "ensure_output_dir", "fingerprint",
           "hash_file", "new_tmp_dir", "remove_leftover_dirs", "replace_dir"]

STORE_FILE = "store.json"
EPISODES_FILE = "episodes.parquet"
RUNS_FILE = "runs.parquet"
REJECTS_FILE = "rejects.jsonl"
SEGMENTS_FILE = "segments.parquet"
SEGMENTS_META_FILE = "segments.json"  # relabel-join sidecar: text cleaning spec, options, joined files
SEGMENT_LABELS_FILE = "segment_labels.parquet"  # every accepted label piece, before duplicates are merged
LABEL_INDEX_FILE = "label_index/timelines.parquet"
LATENCY_DIR = "latency"
INGEST_LOG_DIR = "ingest_log"
ANNOTATIONS_DIR = "annotations"
PROXY_DIR = f"{ANNOTATIONS_DIR}/proxy"
EPISODE_DIR = "episodes"
EPISODE_META = "episode.json"
STEPS_FILE = "steps.parquet"
EPISODE_TIMELINE = "timeline.parquet"
SYNC_QA = "sync_qa.png"


@contextmanager
def store_lock(root: str | Path) -> Iterator[Path]:
    """Hold the one-writer lock of the store at `root` (created if missing) for the block.

    Every stage that rewrites a store (ingest, relabel-join) holds it; a second writer gets a
    ``LockedError`` (an OutputError, exit 1) naming the owner; a lock whose owner died is taken over.
    A store directory this call created and nothing wrote into is removed again.
    """
    root = Path(root)
    created = ensure_output_dir(root, "store")
    try:
        with exclusive_lock(root, "store") as path:
            yield path
    finally:
        if created:
            try:
                root.rmdir()
            except OSError:
                pass  # not empty: the stage wrote the store


F = TypeVar("F", bound=Callable[..., Any])


def with_store_lock(param: str) -> Callable[[F], F]:
    """Decorate a stage so it runs holding `store_lock` on its argument named `param`."""

    def decorate(fn: F) -> F:
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            with store_lock(sig.bind(*args, **kwargs).arguments[param]):
                return fn(*args, **kwargs)

        return wrapper  # type: ignore[return-value]

    return decorate


# ---------------------------------------------------------------------------- frame sources


@dataclass(frozen=True)
class FrameSource:
    """Where a camera's frames live: frames of a video file, or encoded image records.

    ``kind == "video"``: ``path`` is the video file, ``stream`` its video stream index and
    ``time_base`` the stream time base (frame table ``pts`` is in it).
    ``kind == "image_records"``: ``path`` is a Parquet file (relative to the episode directory
    when not absolute) whose ``column`` holds one encoded image (``encoding``: jpeg/png) per row;
    the frame table's ``record`` column points at the row. Timing fields may then be empty.
    """

    kind: str
    path: str
    stream: int = 0
    time_base: tuple[int, int] = (1, 1)
    column: str = "image"
    encoding: str = ""
    width: int = 0
    height: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "path": self.path,
            "stream": self.stream,
            "time_base": list(self.time_base),
            "column": self.column,
            "encoding": self.encoding,
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FrameSource:
        d = dict(d)
        d["time_base"] = tuple(d.get("time_base", (1, 1)))
        return cls(**d)


# Frame table: one row per source frame, in presentation order.
FRAME_SCHEMA = pa.schema(
    [
        ("frame_index", pa.int64()),  # position in presentation order (0..n-1)
        ("pts", pa.int64()),  # container PTS in the source time base (null for image records)
        ("video_time_s", pa.float64()),  # seconds from the first frame's PTS (label timeline)
        ("slot", pa.int64()),  # camera frame number on the fitted clock (drops leave holes)
        ("receive_ns", pa.int64()),  # host receive time as logged (null if unknown)
        ("clock_ns", pa.int64()),  # receive time on the fitted frame clock
        ("capture_ns", pa.int64()),  # clock_ns - latency: when the frame was taken
        ("record", pa.int64()),  # row in the image-record file (null for video)
    ]
)


# Segments table (relabel-join): one labeled demonstration per row. A segment never crosses a
# gap: its identity is (episode_id, run, first_step, last_step), steps inclusive.
SEGMENT_SCHEMA = pa.schema(
    [
        ("segment_id", pa.string()),  # stable hash of (episode, run, first_step, last_step, instruction)
        ("episode_id", pa.string()),
        ("run", pa.int64()),
        ("first_step", pa.int64()),  # step index within the run
        ("last_step", pa.int64()),  # inclusive
        ("n_steps", pa.int64()),
        ("start_ns", pa.int64()),  # tick time of the first step
        ("end_ns", pa.int64()),  # tick time of the last step
        ("instruction_raw", pa.string()),
        ("instruction", pa.string()),  # cleaned
        ("annotator", pa.string()),
        ("label_id", pa.string()),
        ("source_file", pa.string()),
        ("source_row", pa.int64()),
        ("count", pa.int64()),  # exact duplicates merged into this row
    ]
)


# ---------------------------------------------------------------------------- the store


class _Under:
    """A read-only path attribute: the file or directory `name` under the owner's `root`."""

    def __init__(self, name: str):
        self.name = name

    def __get__(self, obj: Any, owner: type | None = None) -> Path:
        if obj is None:  # looked up on the class (introspection): the descriptor itself
            return self  # type: ignore[return-value]
        return obj.root / self.name


@dataclass(frozen=True)
class EpisodeFiles:
    """The files of one episode directory: the store's own, or the temporary one a stage is writing."""

    root: Path
    steps = _Under(STEPS_FILE)
    meta = _Under(EPISODE_META)
    timeline = _Under(EPISODE_TIMELINE)
    sync_qa = _Under(SYNC_QA)

    def frames(self, camera: str) -> Path:
        """`frames.<camera>.parquet`, refused unless the camera name keeps it inside the directory."""
        return safe_child(self.root, f"frames.{camera}.parquet")


@dataclass
class StoreInfo:
    control_rate_hz: float
    pipeline: dict[str, Any]
    format: str = STORE_FORMAT
    version: int = STORE_VERSION
    ltdata_version: str = __version__
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": self.format,
            "version": self.version,
            "ltdata_version": self.ltdata_version,
            "control_rate_hz": self.control_rate_hz,
            "pipeline": self.pipeline,
            "extra": self.extra,
        }


class Store:
    """Read/write access to one store directory. Tables come back as pyarrow Tables."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    # -- creation / opening

    @classmethod
    def create(cls, root: str | Path, info: StoreInfo) -> Store:
        store = cls(root)
        if store.exists():
            old = store.info()
            if old.control_rate_hz != info.control_rate_hz:
                raise LtdataError(
                    f"{store.root}: store holds {old.control_rate_hz} Hz data; refusing to add "
                    f"{info.control_rate_hz} Hz episodes (use another --out)"
                )
        store.root.mkdir(parents=True, exist_ok=True)
        atomic_write_json(store.info_path, info.to_dict())
        return store

    @classmethod
    def open(cls, root: str | Path) -> Store:
        store = cls(root)
        if not store.exists():
            raise InputError(f"{store.root}: not an ltdata store (no {STORE_FILE}); run `ltdata ingest` first")
        info = store.info()
        if info.format != STORE_FORMAT or info.version > STORE_VERSION:
            raise InputError(
                f"{store.root}: store format {info.format} v{info.version} is not readable by "
                f"ltdata {__version__} (reads {STORE_FORMAT} <= v{STORE_VERSION})"
            )
        return store

    def exists(self) -> bool:
        return self.info_path.is_file()

    def info(self) -> StoreInfo:
        d = json.loads(self.info_path.read_text())
        return StoreInfo(
            control_rate_hz=d["control_rate_hz"],
            pipeline=d["pipeline"],
            format=d["format"],
            version=d["version"],
            ltdata_version=d["ltdata_version"],
            extra=d.get("extra", {}),
        )

    @property
    def control_rate_hz(self) -> float:
        return self.info().control_rate_hz

    # -- paths

    info_path = _Under(STORE_FILE)
    episodes_dir = _Under(EPISODE_DIR)
    episodes_path = _Under(EPISODES_FILE)
    runs_path = _Under(RUNS_FILE)
    rejects_path = _Under(REJECTS_FILE)
    segments_path = _Under(SEGMENTS_FILE)
    segments_meta_path = _Under(SEGMENTS_META_FILE)
    segment_labels_path = _Under(SEGMENT_LABELS_FILE)
    label_index_path = _Under(LABEL_INDEX_FILE)
    annotations_dir = _Under(ANNOTATIONS_DIR)
    proxy_dir = _Under(PROXY_DIR)

    def latency_cache_path(self, episode_id: str) -> Path:
        return safe_child(self.root / LATENCY_DIR, f"{episode_id}.json")

    def ingest_log_path(self, key: str) -> Path:
        return safe_child(self.root / INGEST_LOG_DIR, f"{key}.json")

    def episode_dir(self, episode_id: str) -> Path:
        """`episodes/<id>`, refused (LtdataError) unless it resolves inside the store."""
        return safe_child(self.episodes_dir, episode_id)

    def episode_files(self, episode_id: str) -> EpisodeFiles:
        return EpisodeFiles(self.episode_dir(episode_id))

    def steps_path(self, episode_id: str) -> Path:
        return self.episode_files(episode_id).steps

    def frames_path(self, episode_id: str, camera: str) -> Path:
        return self.episode_files(episode_id).frames(camera)

    @contextmanager
    def write_episode(self, episode_id: str) -> Iterator[EpisodeFiles]:
        """The files of a new episode directory, written under a temporary name; it replaces the
        episode's directory whole when the block ends, and is removed if the block raises."""
        final = self.episode_dir(episode_id)
        tmp = new_tmp_dir(final.parent, episode_id)
        try:
            yield EpisodeFiles(tmp)
            replace_dir(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def discard_episode(self, episode_id: str, *, leftovers: bool = False) -> None:
        """Remove an episode's directory; with `leftovers`, also what a killed writer of it left there
        (its temporary and replaced copies: they would otherwise wait for the next run's clean-up)."""
        final = self.episode_dir(episode_id)
        doomed = [final]
        if leftovers and final.parent.is_dir():
            mine = re.compile(rf"\.{re.escape(episode_id)}\.(tmp|old)-[A-Za-z0-9_]+")
            doomed += [p for p in final.parent.iterdir() if mine.fullmatch(p.name)]
        for path in doomed:
            if path.is_symlink():
                path.unlink()
            elif path.exists():
                shutil.rmtree(path)

    # -- consolidated tables

    def episodes(self) -> pa.Table:
        return self._read_table(self.episodes_path)

    def runs(self) -> pa.Table:
        return self._read_table(self.runs_path)

    def segments(self) -> pa.Table | None:
        path = self.segments_path
        return pq.ParquetFile(path).read() if path.exists() else None

    def text_cleaning(self) -> dict[str, Any] | None:
        """The instruction cleaning relabel-join applied (``segments.json``), for trainers to record."""
        path = self.segments_meta_path
        return json.loads(path.read_text()).get("text_cleaning") if path.exists() else None

    def _read_table(self, path: Path) -> pa.Table:
        if not path.exists():
            raise InputError(f"{path}: missing; the store is incomplete (re-run `ltdata ingest`)")
        return pq.ParquetFile(path).read()  # read_table would pull in pyarrow.dataset + pandas

    def episode_ids(self) -> list[str]:
        return self.episodes().column("episode_id").to_pylist()

    # -- per-episode data

    def episode_meta(self, episode_id: str) -> dict[str, Any]:
        path = self.episode_files(episode_id).meta
        if not path.exists():
            raise InputError(f"{path}: episode {episode_id!r} is not in the store")
        return json.loads(path.read_text())

    def steps(self, episode_id: str) -> pa.Table:
        return pq.ParquetFile(self.steps_path(episode_id)).read()

    def frames(self, episode_id: str, camera: str) -> pa.Table:
        return pq.ParquetFile(self.frames_path(episode_id, camera)).read()

    def frame_source(self, episode_id: str, camera: str) -> FrameSource:
        meta = self.episode_meta(episode_id)
        src = FrameSource.from_dict(meta["cameras"][camera]["source"])
        if src.kind == "image_records" and not Path(src.path).is_absolute():
            src = FrameSource.from_dict({**src.to_dict(), "path": str(self.episode_dir(episode_id) / src.path)})
        return src

    # -- rejects

    def rejects(self, stage: str | None = None) -> list[Reject]:
        path = self.rejects_path
        if not path.exists():
            return []
        out = [Reject(**json.loads(line)) for line in path.read_text().splitlines() if line.strip()]
        return [r for r in out if stage is None or r.stage == stage]

    def write_rejects(self, stage: str, rejects: Iterable[Reject]) -> None:
        """Replace this stage's rows of the shared reject report, keeping the other stages' rows."""
        kept = [r for r in self.rejects() if r.stage != stage]
        rows = kept + list(rejects)
        text = "".join(json.dumps({k: getattr(r, k) for k in REJECT_FIELDS}) + "\n" for r in rows)
        atomic_write_bytes(self.rejects_path, text.encode())
