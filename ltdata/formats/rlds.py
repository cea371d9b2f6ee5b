"""RLDS (TFDS) datasets: ltdata's writer (TFRecord or ArrayRecord shards) and readers for any RLDS dir.

Everything format-specific goes through tensorflow-datasets' own API: the features are a
``tfds.features.FeaturesDict`` (steps a nested ``tfds.features.Dataset``), an episode is
``features.encode_example`` + TFDS's ``ExampleSerializer``, shards are written with TensorFlow's
``TFRecordWriter`` or ArrayRecord's writer (the ones TFDS' file adapters use) under TFDS'
shard naming, and ``tfds.folder_dataset.write_metadata`` writes dataset_info.json and
features.json. TFDS itself validates neither encoded image sizes nor instruction bytes: we do.

Dataset: ``DATA_DIR/<name>/<version>/``, loadable with ``tfds.builder_from_directory`` and
``tfds.builder(name, data_dir=DATA_DIR)`` (ArrayRecord: ``tfds.data_source``). One RLDS episode
per output episode; the step/terminal conventions are in docs/rlds.md and :func:`step_flags`.

Parallelism without Beam (:func:`write_dataset`, and the publish stage's workers through
:class:`RldsFormat`): worker processes JPEG-encode and serialize whole episodes; the parent only
appends the serialized bytes to shards in input order and closes a shard once it holds
``shard_bytes``, so the shards are the same for any number of workers. Only a bounded window of
episodes is in flight. TensorFlow and TFDS are imported lazily: ``ltdata`` imports without them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import multiprocessing
import os
import re
import shutil
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Iterator

import numpy as np

from .. import schema
from ..config import RldsConfig
from ..errors import LtdataError, RejectError, UsageError
from ..executor import die_with_parent
from ..extras import require_extra
from ..ids import check_id, safe_child
from ..schema import INSTRUCTION_LENGTH, Reason, Reject

if TYPE_CHECKING:  # the publish stage imports this module; only its types are needed here
    from ..config import Pipeline
    from ..stages.publish import Job, PlannedEpisode, PublishedEpisode
    from ..store import Store

STAGE = "rlds"
JPEG_QUALITY = RldsConfig.jpeg_quality  # the default; a pipeline sets it with [rlds] jpeg_quality
VARIANT_SUFFIX = {"tfrecord": "tfrecord", "array_record": "array_record"}
IMAGE_COLUMN = "image"  # column of the image records files an RLDS import writes

# Episode metadata ltdata writes: name -> kind ("text" | "int" | "float").
EPISODE_METADATA = {
    "episode_id": "text",  # the output episode's key (segment id, or "<episode>:run<r>")
    "source_episode_id": "text",  # the collect episode (store episode id)
    "run": "int",
    "first_step": "int",  # inclusive step range within the run
    "last_step": "int",
    "split": "text",
    "annotator": "text",
    "segment_id": "text",
    "instruction_raw": "text",
    "latency_s": "float",  # camera latency the primary camera's frames were placed with
    "segments": "text",  # --layout collect: JSON list of the run's labeled segments
}


def _tfds():
    return require_extra("tensorflow_datasets", "rlds", "RLDS datasets")  # TensorFlow logs quiet unless asked


# ---------------------------------------------------------------------------- values


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def check_image(data: bytes, height: int, width: int, where: str) -> None:
    """Encoded image bytes must be a decodable RGB image of the declared size (TFDS does not check)."""
    from PIL import Image

    try:
        img = Image.open(io.BytesIO(data))
        size, mode = img.size, img.mode
    except Exception as exc:  # PIL raises many types for bad bytes
        raise RejectError(STAGE, where, "", Reason.DECODE_ERROR, f"not a decodable image: {exc}") from None
    if size != (width, height) or mode not in ("RGB", "YCbCr"):
        raise RejectError(STAGE, where, "", Reason.BAD_FEATURE,
                          f"encoded image is {size[0]}x{size[1]} {mode}; the features declare {width}x{height} RGB")


def instruction_array(text: str, where: str = "") -> np.ndarray:
    """Language-Table convention: UTF-8 bytes, zero padded to int32[INSTRUCTION_LENGTH]."""
    raw = text.encode("utf-8")
    if len(raw) > INSTRUCTION_LENGTH:
        raise RejectError(STAGE, where, "", Reason.BAD_FEATURE,
                          f"instruction is {len(raw)} UTF-8 bytes; {schema.RLDS_INSTRUCTION} holds {INSTRUCTION_LENGTH}")
    out = np.zeros(INSTRUCTION_LENGTH, np.int32)
    out[: len(raw)] = np.frombuffer(raw, np.uint8)
    return out


def instruction_text(values: np.ndarray, where: str) -> str:
    """Inverse of :func:`instruction_array`; clear errors for values that are not zero-padded UTF-8."""
    v = np.asarray(values).astype(np.int64).ravel()
    if np.any((v < 0) | (v > 255)):
        raise RejectError(STAGE, where, "", Reason.BAD_FEATURE, "instruction values outside 0..255 (not bytes)")
    nz = np.flatnonzero(v)
    end = int(nz[-1]) + 1 if nz.size else 0
    if np.any(v[:end] == 0):
        raise RejectError(STAGE, where, "", Reason.BAD_FEATURE, "instruction bytes have a zero before the end (not zero padded)")
    try:
        return bytes(v[:end].astype(np.uint8)).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RejectError(STAGE, where, "", Reason.BAD_FEATURE, f"instruction bytes are not UTF-8: {exc}") from None


def step_flags(n: int, terminal: bool) -> dict[str, np.ndarray]:
    """RLDS step conventions: step i holds observation i and the action taken from it;
    is_first on step 0, is_last on step n-1; a completed demonstration (``terminal``) ends in a
    terminal state: is_terminal and reward 1 on its last step. Discount is 1 throughout."""
    last = np.arange(n) == n - 1
    return {
        schema.RLDS_IS_FIRST: np.arange(n) == 0,
        schema.RLDS_IS_LAST: last,
        schema.RLDS_IS_TERMINAL: last & terminal,
        schema.RLDS_REWARD: (last & terminal).astype(np.float32),
        schema.RLDS_DISCOUNT: np.ones(n, np.float32),
    }


# ---------------------------------------------------------------------------- features


@dataclass(frozen=True)
class RldsSpec:
    """What one RLDS dataset holds. Cameras: the primary one first (it becomes observation/rgb)."""

    name: str
    version: str
    width: int
    height: int
    cameras: tuple[str, ...]
    control_rate_hz: float
    variant: str = "tfrecord"
    shard_bytes: int = 256 << 20
    jpeg_quality: int = JPEG_QUALITY

    def __post_init__(self) -> None:
        check_jpeg_quality(self.jpeg_quality)

    @property
    def dataset_dir(self) -> str:
        return f"{self.name}/{self.version}"

    def image_keys(self) -> dict[str, str]:
        return {cam: schema.rlds_image_key(cam, i == 0) for i, cam in enumerate(self.cameras)}


def check_dataset_name(name: Any, version: Any) -> None:
    """`rlds.name` and `rlds.version` become folders (DATA_DIR/<name>/<version>/): the id rule of
    ltdata/ids.py, and TFDS' own rules (a snake_case name, an x.y.z version)."""
    try:
        check_id(name, "[rlds] name")
        check_id(version, "[rlds] version")
    except LtdataError as exc:
        raise UsageError(str(exc)) from None
    if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
        raise UsageError(f"[rlds] name {name!r}: TFDS dataset names are snake_case (a-z, 0-9, _; a letter first)")
    if not re.fullmatch(r"\d+\.\d+\.\d+", version):
        raise UsageError(f"[rlds] version {version!r}: TFDS versions are MAJOR.MINOR.PATCH, e.g. 1.0.0")


def check_jpeg_quality(q: Any) -> None:
    if isinstance(q, bool) or not isinstance(q, int) or not 1 <= q <= 100:
        raise LtdataError(f"[rlds] jpeg_quality {q!r}: must be an integer in 1..100")


def _set_path(tree: dict[str, Any], path: str, value: Any) -> None:
    *parents, leaf = path.split("/")
    for p in parents:
        tree = tree.setdefault(p, {})
    tree[leaf] = value


def build_features(spec: RldsSpec):
    """The dataset's tfds.features.FeaturesDict (names from ltdata.schema)."""
    tfds = _tfds()
    F = tfds.features
    step: dict[str, Any] = {}
    for key in spec.image_keys().values():
        _set_path(step, key, F.Image(shape=(spec.height, spec.width, 3), dtype=np.uint8, encoding_format="jpeg"))
    for f in schema.VECTOR_FEATURES:
        _set_path(step, f.rlds, F.Tensor(shape=f.shape, dtype=np.float32))
    _set_path(step, schema.RLDS_INSTRUCTION, F.Tensor(shape=(INSTRUCTION_LENGTH,), dtype=np.int32))
    step[schema.RLDS_LANGUAGE] = F.Text()
    step[schema.RLDS_REWARD] = F.Scalar(dtype=np.float32)
    step[schema.RLDS_DISCOUNT] = F.Scalar(dtype=np.float32)
    for flag in (schema.RLDS_IS_FIRST, schema.RLDS_IS_LAST, schema.RLDS_IS_TERMINAL):
        step[flag] = F.Scalar(dtype=np.bool_)
    kinds = {"text": F.Text(), "int": F.Scalar(dtype=np.int64), "float": F.Scalar(dtype=np.float32)}
    meta = {k: kinds[kind] for k, kind in EPISODE_METADATA.items()}
    return F.FeaturesDict({schema.RLDS_STEPS: F.Dataset(step), schema.RLDS_EPISODE_METADATA: meta})


@dataclass
class RldsEpisode:
    """One output episode in memory: per-camera frames (RGB arrays or JPEG bytes), store-named vectors."""

    split: str
    images: dict[str, Any]  # camera -> (n, H, W, 3) uint8 or a list of n encoded JPEGs
    vectors: dict[str, np.ndarray]  # store column -> (n, 2)
    instructions: list[str]  # per step
    terminal: bool
    metadata: dict[str, Any] = field(default_factory=dict)  # EPISODE_METADATA values (missing: empty/0)

    @property
    def n_steps(self) -> int:
        return len(self.instructions)


_BUILT: dict[tuple[int, int, tuple[str, ...]], tuple[Any, Any]] = {}  # per process: building TFDS features is slow


def built_features(spec: RldsSpec) -> tuple[Any, Any]:
    """(FeaturesDict, TFDS ExampleSerializer) of `spec`, built once per process (forked workers inherit them)."""
    key = (spec.height, spec.width, spec.cameras)  # everything build_features reads
    if key not in _BUILT:
        features = build_features(spec)  # imports TFDS (with a clear error when it is missing)
        from tensorflow_datasets.core.example_serializer import ExampleSerializer

        _BUILT[key] = (features, ExampleSerializer(features.get_serialized_info()))
    return _BUILT[key]


class EpisodeEncoder:
    """Episode -> serialized TFDS example. Picklable (only the spec travels)."""

    def __init__(self, spec: RldsSpec):
        self.spec = spec

    def encode(self, ep: RldsEpisode, where: str = "") -> bytes:
        spec, n = self.spec, ep.n_steps
        if n == 0:
            raise RejectError(STAGE, where, "", Reason.TOO_SHORT, "episode has no steps")
        images: dict[str, list[bytes]] = {}
        for cam, key in spec.image_keys().items():
            frames = ep.images[cam]
            if len(frames) != n:
                raise RejectError(STAGE, where, cam, Reason.FRAME_COUNT_MISMATCH, f"{len(frames)} frames for {n} steps")
            if isinstance(frames, np.ndarray):
                if frames.shape[1:] != (spec.height, spec.width, 3) or frames.dtype != np.uint8:
                    raise RejectError(STAGE, where, cam, Reason.BAD_FEATURE,
                                      f"frames are {frames.shape[1:]} {frames.dtype}; expected ({spec.height}, {spec.width}, 3) uint8")
                images[key] = [encode_jpeg(f, spec.jpeg_quality) for f in frames]
            else:
                for i, data in enumerate(frames):
                    check_image(data, spec.height, spec.width, f"{where} {cam} step {i}")
                images[key] = list(frames)
        vecs = {}
        for f in schema.VECTOR_FEATURES:
            v = np.asarray(ep.vectors[f.store], np.float32)
            if v.shape != (n, *f.shape) or not np.all(np.isfinite(v)):
                raise RejectError(STAGE, where, f.store, Reason.BAD_FEATURE, f"shape {v.shape} or non-finite values")
            vecs[f.rlds] = v
        codes = {t: instruction_array(t, where) for t in set(ep.instructions)}
        flags = step_flags(n, ep.terminal)
        steps = []
        for i in range(n):
            step: dict[str, Any] = {}
            for key, frames in images.items():
                _set_path(step, key, frames[i])
            for key, v in vecs.items():
                _set_path(step, key, v[i])
            _set_path(step, schema.RLDS_INSTRUCTION, codes[ep.instructions[i]])
            step[schema.RLDS_LANGUAGE] = ep.instructions[i]
            for k, v in flags.items():
                step[k] = v[i]
            steps.append(step)
        defaults = {"text": "", "int": 0, "float": 0.0}
        meta = {k: ep.metadata.get(k, defaults[kind]) for k, kind in EPISODE_METADATA.items()}
        features, serializer = built_features(spec)
        example = features.encode_example({schema.RLDS_STEPS: steps, schema.RLDS_EPISODE_METADATA: meta})
        # deterministic: protobuf map order otherwise varies between processes (shards must not depend on workers)
        return serializer.get_tf_example(example).SerializeToString(deterministic=True)


# ---------------------------------------------------------------------------- shards + metadata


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
        raise LtdataError(f"unknown RLDS variant {self.spec.variant!r}; choose {' or '.join(VARIANT_SUFFIX)}")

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
        tfds = _tfds()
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


# ---------------------------------------------------------------------------- parallel writing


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


def _ordered_map(fn: Callable[[Any], Any], items: Iterable[Any], workers: int) -> Iterator[Any]:
    """fn over items in input order; at most 2 x workers tasks in flight (bounded memory).

    Workers are forked where the OS can (Linux): a spawned worker spends seconds importing TFDS,
    longer than many datasets take to write; forked ones inherit the parent's built features.
    Forking is safe here although the parent may hold TensorFlow: the workers run only PIL and
    TFDS' TensorFlow-free serializer, never TensorFlow."""
    if workers <= 1:
        yield from map(fn, items)
        return
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(method),
                             initializer=die_with_parent, initargs=(os.getpid(),)) as pool:  # no orphan after kill -9
        window: deque = deque()
        for item in items:
            window.append(pool.submit(fn, item))
            if len(window) >= 2 * workers:
                yield window.popleft().result()
        while window:
            yield window.popleft().result()


@dataclass
class WriteSummary:
    episodes: int
    steps: int
    splits: dict[str, int]
    dataset_dir: Path


def write_dataset(data_dir: str | Path, spec: RldsSpec, items: Iterable[Any], build: Callable[[Any], RldsEpisode], *,
                  workers: int = 1, description: str = "", metadata: dict[str, Any] | None = None,
                  progress: Callable[[int], None] | None = None) -> WriteSummary:
    """Write one RLDS dataset from `items`; `build(item)` (a picklable top-level function) makes
    each episode inside a worker, so items can be cheap references to frames elsewhere."""
    writer = ShardWriter(data_dir, spec)
    encoder = EpisodeEncoder(spec)
    built_features(spec)  # before the workers fork: they inherit the features instead of each building them
    episodes = steps = 0
    pieces = writer.dir / ".pieces"  # records on their way from the workers to the shards
    pieces.mkdir(exist_ok=True)
    tasks = (_EncodeTask(encoder, build, item, f"episode {i}", pieces / f"{i:09d}" if workers > 1 else None)
             for i, item in enumerate(items))
    try:
        for result in _ordered_map(_encode_task, tasks, workers):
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


# ---------------------------------------------------------------------------- reading any RLDS dataset


def find_dataset(path: str | Path) -> Path:
    """The TFDS dataset directory at `path`, or inside it as <name>/<version>/ (a data_dir)."""
    path = Path(path)
    if not path.is_dir():
        raise LtdataError(f"{path}: not a directory")
    if (path / "dataset_info.json").is_file():
        return path
    found = sorted(p.parent for p in path.glob("*/*/dataset_info.json"))
    if len(found) == 1:
        return found[0]
    if found:
        raise LtdataError(f"{path}: holds several TFDS datasets ({', '.join(str(p.relative_to(path)) for p in found)}); "
                          "give one of them")
    raise LtdataError(f"{path}: not a TFDS dataset directory (no dataset_info.json here or in <name>/<version>/)")


def open_builder(path: str | Path):
    """tfds.builder_from_directory with a clear error for directories TFDS cannot read."""
    tfds = _tfds()
    ds_dir = find_dataset(path)
    if not (ds_dir / "features.json").is_file():
        raise LtdataError(f"{ds_dir}: no features.json; TFDS cannot tell what the dataset holds")
    try:
        return tfds.builder_from_directory(str(ds_dir))
    except Exception as exc:
        raise LtdataError(f"{ds_dir}: TFDS cannot open it: {exc}") from None


def feature_at(features: Any, path: str) -> Any:
    """The feature at a "/" path inside a FeaturesDict (descending into the steps Dataset); None if absent."""
    tfds = _tfds()
    node = features
    for part in path.split("/"):
        if isinstance(node, tfds.features.Dataset):
            node = node.feature
        if not isinstance(node, tfds.features.FeaturesDict) or part not in node.keys():
            return None
        node = node[part]
    return node


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, dict):
        out: dict[str, Any] = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}/"))
        return out
    return {prefix[:-1]: tree}


def _stack_steps(steps: Any) -> dict[str, np.ndarray]:
    """Steps as given by tf.data (an iterable of step dicts) or a data source (dict or list) -> path -> array."""
    if isinstance(steps, dict):
        return {k: np.asarray(v) for k, v in _flatten(steps).items()}
    rows = [_flatten(s) for s in steps]
    if not rows:
        return {}
    return {k: np.asarray([r[k] for r in rows], dtype=object if isinstance(rows[0][k], bytes) else None) for k in rows[0]}


def iter_episodes(builder: Any, split: str, image_keys: Iterable[str]) -> Iterator[tuple[dict[str, Any], dict[str, np.ndarray]]]:
    """(top-level values flattened by "/" path, steps stacked by path) per episode, in file order.

    Images stay encoded (bytes). TFRecord datasets are read with tf.data, ArrayRecord ones with
    tfds.data_source (no TensorFlow)."""
    tfds = _tfds()
    decoders: dict[str, Any] = {}
    for key in image_keys:
        _set_path(decoders, key, tfds.decode.SkipDecoding())
    decoders = {schema.RLDS_STEPS: decoders} if decoders else {}
    fmt = str(builder.info.file_format.value if builder.info.file_format else "tfrecord")
    if "array_record" in fmt:
        source = builder.as_data_source(split=split, decoders=decoders or None)
        examples: Iterable[Any] = (source[i] for i in range(len(source)))
    else:
        # one shard at a time: episodes come in shard order (TFDS otherwise interleaves 16 shards)
        ds = builder.as_dataset(split=split, decoders=decoders or None, shuffle_files=False,
                                read_config=tfds.ReadConfig(interleave_cycle_length=1))
        examples = tfds.as_numpy(ds)
    for ex in examples:
        top = {k: v for k, v in _flatten({k: v for k, v in ex.items() if k != schema.RLDS_STEPS}).items()}
        yield top, _stack_steps(ex[schema.RLDS_STEPS])


# ---------------------------------------------------------------------------- the publish format


class _RldsSink:
    """Worker side of `publish --format rlds`: JPEG-encodes each frame as it arrives and, once the
    episode is complete, serializes it (TFDS) into one record piece file. Everything costly runs
    in the publish workers; the parent only appends the bytes to shards."""

    def __init__(self, spec: RldsSpec, work_dir: Path, key: str):
        self.spec, self.key = spec, key
        self.path = work_dir / f"{hashlib.blake2b(key.encode(), digest_size=10).hexdigest()}.record"
        self.frames: dict[str, list[bytes]] = {}

    def add_frame(self, camera: str, rgb: np.ndarray) -> None:
        self.frames.setdefault(camera, []).append(encode_jpeg(rgb, self.spec.jpeg_quality))

    def finish(self, episode: PublishedEpisode) -> dict[str, Any]:
        from ..store import atomic_write_bytes

        rec = _published_episode(episode, self.frames, self.spec.cameras[0])
        atomic_write_bytes(self.path, EpisodeEncoder(self.spec).encode(rec, self.key))
        return {"pieces": {"record": {"path": str(self.path)}}, "split": rec.split, "steps": rec.n_steps,
                "tasks": sorted({t for t in rec.instructions if t})}

    def abort(self) -> None:
        self.path.unlink(missing_ok=True)


def step_instructions(planned_task: str, n: int, first_step: int, segments: list[dict[str, Any]] | None) -> list[str]:
    """Per-step language: the segment's instruction, or (collect layout) the instruction of the
    labeled segment covering each step (the earliest-starting one where they overlap; "" where none)."""
    if segments is None:
        return [planned_task] * n
    out = [""] * n
    for seg in sorted(segments, key=lambda s: (s["first_frame"], s["last_frame"]), reverse=True):
        lo, hi = max(seg["first_frame"] - first_step, 0), min(seg["last_frame"] - first_step, n - 1)
        out[lo : hi + 1] = [seg["instruction"]] * max(hi - lo + 1, 0)
    return out


class RldsFormat:
    """`ltdata publish --format rlds`: plugs into the publish stage's DatasetFormat interface.

    The registry holds an unbound instance; :meth:`bind` gives the configured one that travels
    (pickled) to the publish workers, whose sinks serialize episodes with the same spec."""

    name = "rlds"

    def __init__(self, config: RldsConfig | None = None, primary: str = ""):
        self.config = config or RldsConfig()
        self.primary = primary  # the store's primary camera: it becomes observation/rgb

    def bind(self, pipeline: Pipeline, store: Store) -> RldsFormat:
        """A copy configured by the pipeline's [rlds] section and the store's primary camera."""
        rows = store.episodes().select(["primary_camera"]).to_pylist()
        check_jpeg_quality(pipeline.rlds.jpeg_quality)  # before any work starts, not in a worker
        check_dataset_name(pipeline.rlds.name, pipeline.rlds.version)
        return RldsFormat(pipeline.rlds, rows[0]["primary_camera"] if rows else "")

    def settings(self) -> dict[str, Any]:
        """What the serialized records depend on beyond the publish job (part of the publish fingerprints)."""
        return {"rlds": dataclasses.asdict(self.config), "primary": self.primary}

    def spec_for(self, width: int, height: int, cameras: tuple[str, ...], fps: float = 0.0) -> RldsSpec:
        cfg = self.config
        cams = (self.primary, *[c for c in cameras if c != self.primary]) if self.primary in cameras else cameras
        return RldsSpec(cfg.name, cfg.version, width, height, tuple(cams), float(fps), cfg.variant,
                        int(cfg.shard_size_mb * (1 << 20)), cfg.jpeg_quality)

    def spec(self, job: Job) -> RldsSpec:
        return self.spec_for(job.width, job.height, job.cameras, job.fps)

    def sinks(self, job: Job, work_dir: Path, episodes: tuple[PlannedEpisode, ...]) -> list[_RldsSink]:
        spec = self.spec(job)
        return [_RldsSink(spec, work_dir, p.key) for p in episodes]

    def is_dataset(self, path: Path) -> bool:
        try:
            find_dataset(path)
        except LtdataError:
            return False
        return True

    def published_keys(self, path: Path) -> set[str]:
        raise LtdataError(f"{path}: --append is not supported for RLDS datasets; publish the store again (the "
                          "output does not depend on --workers, so a full re-publish gives the same shards)")

    def write(self, root: Path, job: Job, episodes: Iterator[PublishedEpisode], info: dict[str, Any],
              append_from: Path | None) -> dict[str, Any]:
        if append_from is not None:
            self.published_keys(append_from)
        spec = self.spec(job)
        writer = ShardWriter(root, spec)
        n_eps = n_steps = 0
        tasks: set[str] = set()
        for ep in episodes:
            art = ep.artifacts
            writer.add(art["split"], Path(art["pieces"]["record"]["path"]).read_bytes())
            n_eps += 1
            n_steps += art["steps"]
            tasks.update(art["tasks"])
        if n_eps == 0:
            return {"episodes": 0, "frames": 0, "tasks": 0, "splits": {}}
        extra = {"ltdata": {k: info[k] for k in ("ltdata_fingerprint", "layout", "split_rule", "validation_share", "store")
                            if k in info}}
        splits = writer.finish(f"Language-conditioned robot episodes published by ltdata ({info.get('layout', '')} layout).",
                               extra)
        return {"episodes": n_eps, "frames": n_steps, "tasks": len(tasks), "splits": splits}


def _published_episode(ep: PublishedEpisode, frames: dict[str, list[bytes]], primary: str) -> RldsEpisode:
    p = ep.planned
    prov = p.provenance
    latency = json.loads(ep.sidecar.get("latency_s", "{}"))
    collect = "segments" in prov
    segments = prov.get("segments")
    segments = json.loads(segments) if isinstance(segments, str) else segments  # the publish stage's list (older: JSON)
    meta = {"episode_id": p.key, "source_episode_id": p.source, "run": p.run, "first_step": p.first_step,
            "last_step": p.last_step, "split": p.split, "annotator": prov.get("annotator") or "",
            "segment_id": prov.get("segment_id") or "", "instruction_raw": prov.get("instruction_raw") or "",
            "latency_s": float(latency.get(primary, 0.0)),
            "segments": json.dumps(segments, sort_keys=True) if collect else ""}
    return RldsEpisode(p.split, frames, ep.vectors, step_instructions(p.task, ep.length, p.first_step, segments),
                       terminal=not collect, metadata=meta)
