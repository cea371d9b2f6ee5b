"""RLDS shards: serialized episodes -> TFRecord or ArrayRecord shards under TFDS' naming, plus
dataset_info.json / features.json (``tfds.folder_dataset.write_metadata``).

Parallelism without Beam (:func:`write_dataset`, and the publish stage's workers through
``RldsFormat``): worker processes JPEG-encode and serialize whole episodes; the parent only
appends the serialized bytes to shards in input order and closes a shard once it holds
``shard_bytes``, so the shards are the same for any number of workers. The executor's
``map_ordered`` keeps only a bounded window of episodes in flight.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ...errors import LtdataError, RejectError, UsageError
from ...executor import Executor, LocalExecutor, fork_if_available
from ...extras import require_extra
from ...ids import safe_child
from ...schema import Reject
from .encode import EpisodeEncoder, RldsEpisode
from .spec import RldsSpec, built_features, check_dataset_name
from .values import load_tfds

VARIANT_SUFFIX = {"tfrecord": "tfrecord", "array_record": "array_record"}


class _Shards:
    def __init__(self):
        self.paths: list[Path] = []
        self.lengths: list[int] = []
        self.bytes: list[int] = []
        self.writer: Any = None


class ShardWriter:
    """Serialized episodes -> shards per split, in the order given; a shard closes at shard_bytes."""

    def __init__(self, data_dir: str | Path, spec: RldsSpec):
        self.spec = spec
        check_dataset_name(spec.name, spec.version)
        self.dir = safe_child(data_dir, spec.name, spec.version)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.splits: dict[str, _Shards] = {}

    def _open(self, path: Path) -> Any:
        if self.spec.variant == "tfrecord":
            tf = require_extra("tensorflow", "rlds", "RLDS tfrecord shards")
            return tf.io.TFRecordWriter(str(path))
        if self.spec.variant == "array_record":
            from array_record.python.array_record_module import ArrayRecordWriter

            return ArrayRecordWriter(str(path), "group_size:1")  # TFDS' setting: random access per record
        raise UsageError(f"unknown RLDS variant {self.spec.variant!r}; choose {' or '.join(VARIANT_SUFFIX)}")

    def add(self, split: str, record: bytes) -> None:
        s = self.splits.setdefault(split, _Shards())
        if s.writer is None or s.bytes[-1] >= self.spec.shard_bytes:
            if s.writer is not None:
                s.writer.close()
            s.paths.append(self.dir / f".{split}-{len(s.paths):05d}.partial")
            s.writer = self._open(s.paths[-1])
            s.lengths.append(0)
            s.bytes.append(0)
        s.writer.write(record)
        s.lengths[-1] += 1
        s.bytes[-1] += len(record)

    def finish(self, description: str = "", metadata: dict[str, Any] | None = None) -> dict[str, int]:
        """Name the shards, write dataset_info.json/features.json/metadata.json once; episodes per split.

        No read-back check (TFDS' ``check_data`` builds a tf.data pipeline, ~0.5 s): the tests load what we write."""
        if not self.splits:
            raise LtdataError(f"{self.dir}: no episodes to write")
        tfds = load_tfds()
        from tensorflow_datasets.core import naming

        infos = []
        for split, s in sorted(self.splits.items()):
            s.writer.close()
            template = naming.ShardedFileTemplate(data_dir=self.dir, dataset_name=self.spec.name, split=split,
                                                  filetype_suffix=VARIANT_SUFFIX[self.spec.variant])
            for i, path in enumerate(s.paths):
                path.rename(template.sharded_filepath(shard_index=i, num_shards=len(s.paths)))
            infos.append(tfds.core.SplitInfo(name=split, shard_lengths=list(s.lengths), num_bytes=sum(s.bytes)))
        meta = {"control_rate_hz": self.spec.control_rate_hz, **(metadata or {})}
        try:
            tfds.folder_dataset.write_metadata(
                data_dir=self.dir, features=built_features(self.spec)[0], split_infos=infos, version=self.spec.version,
                check_data=False, description=description,
                metadata=tfds.core.MetadataDict(meta))
        except Exception as exc:
            raise LtdataError(f"{self.dir}: TFDS rejected the dataset metadata: {exc}") from exc
        return {split: sum(s.lengths) for split, s in self.splits.items()}


@dataclass(frozen=True)
class _EncodeTask:
    encoder: EpisodeEncoder
    build: Callable[[Any], RldsEpisode]
    item: Any
    where: str
    piece: Path | None  # where a worker process leaves the record (None: return the bytes)


def _encode_task(task: _EncodeTask) -> tuple[str, bytes | Path, int] | Reject:
    """Runs in a worker; a bad episode comes back as its Reject (exceptions do not pickle well).

    A worker process writes the record to a piece file and returns its path: records of ~12 KB
    per step through the result pipe (64 KB at a time) would make every worker wait for the
    parent to be scheduled, which on a busy machine stalls the workers."""
    try:
        ep = task.build(task.item)
        record = task.encoder.encode(ep, task.where)
    except RejectError as exc:
        return exc.reject
    if task.piece is None:
        return ep.split, record, ep.n_steps
    task.piece.write_bytes(record)
    return ep.split, task.piece, ep.n_steps


@dataclass
class WriteSummary:
    episodes: int
    steps: int
    splits: dict[str, int]
    dataset_dir: Path


def write_dataset(data_dir: str | Path, spec: RldsSpec, items: Iterable[Any], build: Callable[[Any], RldsEpisode], *,
                  workers: int = 1, executor: Executor | None = None, description: str = "",
                  metadata: dict[str, Any] | None = None,
                  progress: Callable[[int], None] | None = None) -> WriteSummary:
    """Write one RLDS dataset from `items`; `build(item)` (a picklable top-level function) makes
    each episode inside a worker, so items can be cheap references to frames elsewhere.

    Workers (`executor`, default `workers` local ones) are forked where the OS can (Linux): a
    spawned worker spends seconds importing TFDS, longer than many datasets take to write; forked
    ones inherit the parent's built features. Forking is safe here although the parent may hold
    TensorFlow: the workers run only PIL and TFDS' TensorFlow-free serializer, never TensorFlow."""
    if executor is None:
        executor = LocalExecutor(workers, start_method=fork_if_available())
    in_workers = not isinstance(executor, LocalExecutor) or executor.workers > 1  # records come back as files
    writer = ShardWriter(data_dir, spec)
    encoder = EpisodeEncoder(spec)
    built_features(spec)  # before the workers fork: they inherit the features instead of each building them
    episodes = steps = 0
    pieces = writer.dir / ".pieces"  # records on their way from the workers to the shards
    pieces.mkdir(exist_ok=True)
    tasks = (_EncodeTask(encoder, build, item, f"episode {i}", pieces / f"{i:09d}" if in_workers else None)
             for i, item in enumerate(items))
    try:
        for result in executor.map_ordered(_encode_task, tasks):
            if isinstance(result, Reject):
                raise RejectError(result.stage, result.file, result.record, result.reason, result.message)
            split, record, n = result
            if isinstance(record, Path):
                record, path = record.read_bytes(), record
                path.unlink()
            writer.add(split, record)
            episodes += 1
            steps += n
            if progress:
                progress(n)
    finally:
        shutil.rmtree(pieces, ignore_errors=True)
    splits = writer.finish(description, metadata)
    return WriteSummary(episodes, steps, splits, writer.dir)
