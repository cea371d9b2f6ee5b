"""`ltdata ingest --from rlds DIR`: an RLDS (TFDS) dataset -> episodes of an ltdata store.

Each RLDS episode becomes one store episode with one run: its steps as synced steps (timing
synthetic from the step index at the pipeline's control rate, since RLDS records no rate), its
encoded images as an image-record frame source (``images.<camera>.parquet`` in the episode
directory, copied as they are, never re-encoded) and its instruction(s) as segments: one per
stretch of steps with the same non-empty instruction. The store then reads these episodes like
ingested ones, so `ltdata publish` and `ltdata relabel-join` work on them unchanged.

Keys default to the public Language-Table schema; `[rlds_import]` in the pipeline maps other
Open-X datasets. Episodes with bad values are rejected with their split and index (never
dropped silently): read = imported + rejected, checked at the end.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .. import schema
from ..config import Pipeline, RldsImportConfig
from ..errors import LtdataError, RejectError, StrictError
from ..formats import rlds
from ..labels.text import clean_text
from ..schema import NS_PER_S, Reason, Reject
from ..store import (
    EPISODE_META,
    EPISODES_FILE,
    FRAME_SCHEMA,
    RUNS_FILE,
    SEGMENTS_FILE,
    FrameSource,
    Store,
    StoreInfo,
    atomic_write_json,
    atomic_write_parquet,
    fingerprint,
    hash_file,
    new_tmp_dir,
    replace_dir,
    with_store_lock,
)
from ..sync.align import Aligned
from .ingest import EPISODE_TABLE_SCHEMA, RUN_TABLE_SCHEMA, run_rows, steps_table
from .relabel_join import LABEL_SCHEMA, merge_segments

STAGE = "ingest_rlds"
LATENCY_METHOD = "rlds"  # frames come already paired with their steps: no latency was applied


# ---------------------------------------------------------------------------- what the dataset holds


@dataclass(frozen=True)
class Layout:
    """The validated mapping of one dataset's features onto the store."""

    image: str
    height: int | None
    width: int | None
    encoding: str
    effector: str
    target: str
    action: str
    instruction: str
    instruction_bytes: bool  # int32 UTF-8 bytes (Language-Table) vs a string feature (Open-X)
    episode_id: str | None  # flattened top-level path, None: <split>-<index>


def _paths(feature: Any, prefix: str = "") -> list[str]:
    tfds = rlds._tfds()
    if isinstance(feature, tfds.features.Dataset):
        feature = feature.feature
    if isinstance(feature, tfds.features.FeaturesDict):
        return [p for k in sorted(feature.keys()) for p in _paths(feature[k], f"{prefix}{k}/")]
    return [prefix[:-1]]


def _missing(ds_dir: Path, what: str, key: str, features: Any) -> LtdataError:
    have = _paths(rlds.feature_at(features, schema.RLDS_STEPS)) if rlds.feature_at(features, schema.RLDS_STEPS) else []
    return LtdataError(f"{ds_dir / 'features.json'}: no step feature {key!r} ([rlds_import].{what} in the pipeline); "
                       f"the steps hold: {', '.join(have) or 'nothing'}")


def _vector(ds_dir: Path, features: Any, what: str, key: str, dims: list[int]) -> str:
    tfds = rlds._tfds()
    f = rlds.feature_at(features, f"{schema.RLDS_STEPS}/{key}")
    if f is None:
        raise _missing(ds_dir, what, key, features)
    shape = getattr(f, "shape", None)
    if not isinstance(f, tfds.features.Tensor) or shape is None or len(shape) != 1 or not np.issubdtype(f.np_dtype, np.number):
        raise LtdataError(f"{ds_dir / 'features.json'}: step feature {key!r} is {f!r}; expected a 1-D numeric tensor")
    if len(dims) != 2 or shape[0] is None or max(dims) >= shape[0] or min(dims) < 0:
        raise LtdataError(f"{ds_dir / 'features.json'}: step feature {key!r} has shape {shape}; [rlds_import].{what}_dims "
                          f"{dims} must pick 2 of its components")
    return key


def check_features(ds_dir: Path, builder: Any, cfg: RldsImportConfig) -> Layout:
    """Fail early, naming features.json and the key, when the dataset does not hold what the mapping says."""
    tfds = rlds._tfds()
    features = builder.info.features
    steps = rlds.feature_at(features, schema.RLDS_STEPS)
    if not isinstance(steps, tfds.features.Dataset):
        raise LtdataError(f"{ds_dir / 'features.json'}: no {schema.RLDS_STEPS!r} sequence; not an RLDS dataset")
    img = rlds.feature_at(features, f"{schema.RLDS_STEPS}/{cfg.image}")
    if img is None:
        raise _missing(ds_dir, "image", cfg.image, features)
    if not isinstance(img, tfds.features.Image) or img.shape[-1] != 3:
        raise LtdataError(f"{ds_dir / 'features.json'}: step feature {cfg.image!r} is {img!r}; expected a 3-channel Image")
    effector = _vector(ds_dir, features, "effector", cfg.effector, cfg.effector_dims)
    target = _vector(ds_dir, features, "effector", cfg.effector_target, cfg.effector_dims) if cfg.effector_target else effector
    action = _vector(ds_dir, features, "action", cfg.action, cfg.action_dims)
    instr = rlds.feature_at(features, f"{schema.RLDS_STEPS}/{cfg.instruction}")
    if instr is None:
        raise _missing(ds_dir, "instruction", cfg.instruction, features)
    if isinstance(instr, tfds.features.Text):
        as_bytes = False
    elif isinstance(instr, tfds.features.Tensor) and len(instr.shape) == 1 and np.issubdtype(instr.np_dtype, np.integer):
        as_bytes = True
    else:
        raise LtdataError(f"{ds_dir / 'features.json'}: step feature {cfg.instruction!r} is {instr!r}; expected a string "
                          f"or int32[{schema.INSTRUCTION_LENGTH}] UTF-8 bytes")
    if cfg.episode_id:
        if rlds.feature_at(features, cfg.episode_id) is None:
            raise LtdataError(f"{ds_dir / 'features.json'}: no episode feature {cfg.episode_id!r} ([rlds_import].episode_id)")
        eid: str | None = cfg.episode_id
    else:
        eid = next((k for k in (schema.RLDS_EPISODE_ID, schema.RLDS_METADATA_EPISODE_ID)
                    if rlds.feature_at(features, k) is not None), None)
    h, w = img.shape[0], img.shape[1]
    return Layout(cfg.image, h, w, img.encoding_format or "", effector, target, action, cfg.instruction, as_bytes, eid)


# ---------------------------------------------------------------------------- one episode


@dataclass
class EpisodeArrays:
    episode_id: str
    images: list[bytes]
    effector: np.ndarray
    target: np.ndarray
    action: np.ndarray
    instructions: list[str]
    encoding: str
    width: int
    height: int
    extras: dict[str, Any] = field(default_factory=dict)  # reward / terminal summary, kept in episode.json


def _safe_id(value: Any) -> str:
    text = value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "episode"


def _image_format(data: bytes) -> str:
    from PIL import Image
    import io

    return (Image.open(io.BytesIO(data)).format or "").lower()


def episode_arrays(layout: Layout, cfg: RldsImportConfig, top: dict[str, Any], steps: dict[str, np.ndarray],
                   eid: str, where: str) -> EpisodeArrays:
    """Validated store values of one RLDS episode; RejectError names the split/index and step."""
    n = len(steps.get(layout.action, []))
    if n == 0:
        raise RejectError(STAGE, where, "", Reason.TOO_SHORT, "episode has no steps")
    images = [bytes(b) for b in steps[layout.image]]
    first = images[0]
    try:
        from PIL import Image
        import io

        width, height = Image.open(io.BytesIO(first)).size
    except Exception as exc:  # PIL raises many types for bad bytes
        raise RejectError(STAGE, where, "step 0", Reason.DECODE_ERROR, f"{layout.image}: not a decodable image: {exc}") from None
    if layout.height is not None and layout.width is not None:
        height, width = layout.height, layout.width
    for i, data in enumerate(images):
        try:
            rlds.check_image(data, height, width, where)
        except RejectError as exc:
            raise RejectError(STAGE, where, f"step {i}", exc.reject.reason, f"{layout.image}: {exc.reject.message}") from None
    encoding = _image_format(first)

    def vec(key: str, dims: list[int]) -> np.ndarray:
        v = np.asarray(steps[key], np.float64)
        if v.ndim != 2 or v.shape[0] != n:
            raise RejectError(STAGE, where, "", Reason.BAD_FEATURE, f"{key}: shape {v.shape}, expected ({n}, d)")
        v = v[:, dims]
        bad = np.flatnonzero(~np.all(np.isfinite(v), axis=1))
        if bad.size:
            raise RejectError(STAGE, where, f"step {int(bad[0])}", Reason.NON_FINITE, f"{key} is NaN/inf")
        return v

    effector = vec(layout.effector, cfg.effector_dims)
    target = vec(layout.target, cfg.effector_dims)
    action = vec(layout.action, cfg.action_dims)
    raw = steps[layout.instruction]
    instructions = []
    for i in range(n):
        if layout.instruction_bytes:
            instructions.append(rlds.instruction_text(raw[i], f"{where} step {i}"))
        else:
            value = raw[i]
            try:
                instructions.append(value.decode("utf-8") if isinstance(value, bytes) else str(value))
            except UnicodeDecodeError as exc:
                raise RejectError(STAGE, where, f"step {i}", Reason.BAD_FEATURE,
                                  f"{layout.instruction}: not UTF-8: {exc}") from None
    extras = {}
    if schema.RLDS_REWARD in steps:
        extras["reward_sum"] = float(np.sum(np.asarray(steps[schema.RLDS_REWARD], np.float64)))
    if schema.RLDS_IS_TERMINAL in steps:
        extras["is_terminal"] = bool(np.asarray(steps[schema.RLDS_IS_TERMINAL])[-1])
    return EpisodeArrays(eid, images, effector, target, action, instructions, encoding, width, height, extras)


def _aligned(ep: EpisodeArrays, camera: str, period_ns: int) -> Aligned:
    """The episode as one run of synced steps; tick = step index, frame k = step k."""
    n = len(ep.images)
    idx = np.arange(n, dtype=np.int64)
    time_ns = idx * period_ns
    return Aligned(tick=idx, time_ns=time_ns, run=np.zeros(n, np.int32), step=idx.astype(np.int32),
                   effector=ep.effector, target=ep.target, action=ep.action, extra={},
                   frame_index={camera: idx}, capture_ns={camera: time_ns}, offset_ns={camera: np.zeros(n, np.int64)},
                   grid_ticks=n)


def _record(ep: EpisodeArrays, aligned: Aligned, camera: str, period_ns: int, source: dict[str, Any],
            fp: str) -> dict[str, Any]:
    """The episode's merge record: its episodes.parquet row and runs.parquet rows."""
    n = aligned.n_steps
    row = {"episode_id": ep.episode_id, "robot_id": "", "operator": "", "raw_dir": source["dataset"],
           "primary_camera": camera, "cameras": [camera], "n_steps": n, "n_runs": 1, "start_ns": 0,
           "end_ns": int(aligned.time_ns[-1]), "duration_s": n * period_ns / NS_PER_S, "latency_s": 0.0,
           "latency_method": LATENCY_METHOD, "fingerprint": fp, "metadata": json.dumps(source, sort_keys=True)}
    return {"row": row, "runs": run_rows(ep.episode_id, aligned)}


def _write_episode(store: Store, ep: EpisodeArrays, aligned: Aligned, camera: str, period_ns: int,
                   source: dict[str, Any], fp: str, runs: list[dict[str, Any]]) -> None:
    """The episode directory, atomically: images, steps, frame table, episode.json."""
    n = aligned.n_steps
    idx, time_ns = aligned.tick, aligned.time_ns
    frames = pa.Table.from_arrays(
        [pa.array(idx), pa.nulls(n, pa.int64()), pa.array(time_ns / NS_PER_S), pa.array(idx), pa.nulls(n, pa.int64()),
         pa.array(time_ns), pa.array(time_ns), pa.array(idx)], schema=FRAME_SCHEMA)
    image_file = f"images.{camera}.parquet"
    final = store.episode_dir(ep.episode_id)
    tmp = new_tmp_dir(final.parent, ep.episode_id)
    try:
        atomic_write_parquet(tmp / image_file, pa.table({rlds.IMAGE_COLUMN: pa.array(ep.images, pa.binary())}))
        atomic_write_parquet(tmp / "steps.parquet", steps_table(ep.episode_id, aligned))
        atomic_write_parquet(tmp / f"frames.{camera}.parquet", frames)
        src = FrameSource("image_records", image_file, column=rlds.IMAGE_COLUMN, encoding=ep.encoding,
                          width=ep.width, height=ep.height)
        atomic_write_json(tmp / EPISODE_META, {
            "episode_id": ep.episode_id,
            "raw_dir": source["dataset"],
            "fingerprint": fp,
            "control_rate_hz": NS_PER_S / period_ns,
            "metadata": source,
            "primary_camera": camera,
            "cameras": {camera: {"source": src.to_dict(), "codec": ep.encoding, "n_frames": n, "time_unit": "s",
                                 "clock": {"synthetic": "step index / control rate"},
                                 "latency": {"latency_s": 0.0, "method": LATENCY_METHOD, "stderr_s": None, "estimate_s": None},
                                 "frame_tolerance_ns": 0}},
            "counts": {"grid_ticks": n, "steps": n, "runs": 1, "dropped_steps": 0},
            "runs": runs,
            "rlds": ep.extras,
        })
        replace_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _label_rows(ep: EpisodeArrays, period_ns: int, source: dict[str, Any], row: int, annotator: str,
                nfkc: bool, lowercase: bool) -> list[dict[str, Any]]:
    """One label per stretch of equal, non-empty instructions (Language-Table: one per episode)."""
    out, start = [], 0
    texts = ep.instructions
    for i in range(1, len(texts) + 1):
        if i == len(texts) or texts[i] != texts[start]:
            if texts[start].strip():
                out.append({"episode_id": ep.episode_id, "run": 0, "first_step": start, "last_step": i - 1,
                            "n_steps": i - start, "start_ns": start * period_ns, "end_ns": (i - 1) * period_ns,
                            "instruction_raw": texts[start],
                            "instruction": clean_text(texts[start], nfkc=nfkc, lowercase=lowercase),
                            "annotator": annotator, "label_id": f"{source['split']}[{source['index']}]",
                            "source_file": source["dataset"], "source_row": row})
            start = i
    return out


# ---------------------------------------------------------------------------- the stage


@dataclass
class RldsImportReport:
    store: Path
    dataset: Path
    episodes_read: int
    episodes: int
    rejected_episodes: int
    resumed: int
    steps: int
    segments: int
    unlabeled_steps: int
    rejects: list[Reject]

    def summary(self) -> dict[str, Any]:
        return {"store": str(self.store), "dataset": str(self.dataset), "episodes_read": self.episodes_read,
                "episodes": self.episodes, "rejected_episodes": self.rejected_episodes, "resumed": self.resumed,
                "steps": self.steps, "segments": self.segments, "unlabeled_steps": self.unlabeled_steps,
                "rejects": len(self.rejects)}


def _dataset_hash(ds_dir: Path) -> str:
    """Metadata contents + shard names and sizes: cheap, and changes whenever the data does."""
    parts = [hash_file(ds_dir / f) for f in ("dataset_info.json", "features.json") if (ds_dir / f).exists()]
    parts += [f"{p.name}:{p.stat().st_size}" for p in sorted(ds_dir.iterdir()) if p.is_file() and "-of-" in p.name]
    return fingerprint({"files": parts})


@with_store_lock("out")  # one writer per store, as plain ingest
def import_rlds(rlds_dir: str | Path, out: str | Path, pipeline: Pipeline, *, strict: bool = False,
                progress: Callable[[int, int], None] | None = None) -> RldsImportReport:
    """Import every episode of the RLDS dataset at `rlds_dir` into the store at `out`."""
    cfg = pipeline.rlds_import
    ds_dir = rlds.find_dataset(rlds_dir).resolve()
    builder = rlds.open_builder(ds_dir)
    layout = check_features(ds_dir, builder, cfg)
    rate = pipeline.sync.control_rate_hz
    declared = (builder.info.metadata or {}).get("control_rate_hz")
    if declared is not None and float(declared) != float(rate):
        raise LtdataError(f"{ds_dir}: the dataset says control_rate_hz={declared} but the pipeline says {rate:g} Hz; "
                          "use a pipeline (or --control-rate) with the dataset's rate")
    splits = cfg.splits or sorted(builder.info.splits)
    unknown = sorted(set(splits) - set(builder.info.splits))
    if unknown:
        raise LtdataError(f"{ds_dir}: no split(s) {unknown}; the dataset has {sorted(builder.info.splits)}")
    period_ns = round(NS_PER_S / rate)
    store = Store.create(out, StoreInfo(control_rate_hz=rate, pipeline=pipeline.to_dict()))
    ds_hash = _dataset_hash(ds_dir)
    cfg_fp = {"rlds_import": pipeline.rlds_import.__dict__, "rate": rate, "labels": pipeline.labels.__dict__}
    total = sum(builder.info.splits[s].num_examples for s in splits)

    records: dict[str, dict[str, Any]] = {}
    labels: list[dict[str, Any]] = []
    rejects: list[Reject] = []
    read = resumed = unlabeled = 0
    for split in splits:
        for index, (top, steps) in enumerate(rlds.iter_episodes(builder, split, [layout.image])):
            row = read
            read += 1
            where = f"{ds_dir} [{split}[{index}]]"
            eid = _safe_id(top[layout.episode_id]) if layout.episode_id else f"{split}-{index:06d}"
            source = {"dataset": str(ds_dir), "split": split, "index": index, "rlds_episode_id": eid}
            try:
                if eid in records:
                    raise RejectError(STAGE, str(ds_dir), f"{split}[{index}]", Reason.DUPLICATE_EPISODE,
                                      f"episode id {eid!r} already used by {records[eid]['where']}")
                ep = episode_arrays(layout, cfg, top, steps, eid, where)
            except RejectError as exc:
                r = exc.reject
                rejects.append(Reject(STAGE, str(ds_dir), f"{split}[{index}] {eid}" + (f" {r.record}" if r.record else ""),
                                      r.reason, r.message))
                if strict:
                    raise StrictError(f"--strict: {rejects[-1]}") from None
                if progress:
                    progress(read, total)
                continue
            fp = fingerprint(cfg_fp, [ds_hash, split, str(index)])
            aligned = _aligned(ep, cfg.camera, period_ns)
            rec = _record(ep, aligned, cfg.camera, period_ns, source, fp)
            meta_path = store.episode_dir(eid) / EPISODE_META
            if meta_path.exists() and json.loads(meta_path.read_text()).get("fingerprint") == fp:
                resumed += 1
            else:
                _write_episode(store, ep, aligned, cfg.camera, period_ns, source, fp, rec["runs"])
            records[eid] = {**rec, "where": f"{split}[{index}]"}
            pieces = _label_rows(ep, period_ns, source, row, cfg.annotator, pipeline.labels.nfkc, pipeline.labels.lowercase)
            unlabeled += len(ep.images) - sum(p["n_steps"] for p in pieces)
            labels.extend(pieces)
            if progress:
                progress(read, total)
    if read != len(records) + len(rejects):  # every episode read is imported or rejected
        raise LtdataError(f"{ds_dir}: read {read} episodes but imported {len(records)} and rejected {len(rejects)}")
    if read != total:
        raise LtdataError(f"{ds_dir}: dataset_info.json lists {total} episodes in {splits} but {read} were read")
    n_segments = _merge(store, ds_dir, records, labels, rejects)
    return RldsImportReport(store.root, ds_dir, read, len(records), len(rejects), resumed,
                            sum(r["row"]["n_steps"] for r in records.values()), n_segments, unlabeled, rejects)


def _merge(store: Store, ds_dir: Path, records: dict[str, dict[str, Any]], labels: list[dict[str, Any]],
           rejects: list[Reject]) -> int:
    """Consolidated tables: this import's episodes and segments replace theirs; other sources' episodes stay,
    earlier imports of this dataset that are no longer in it (e.g. now rejected) go."""
    rows = {eid: rec["row"] for eid, rec in records.items()}
    runs = {eid: rec["runs"] for eid, rec in records.items()}
    old_eps = store.root / EPISODES_FILE
    if old_eps.exists():
        old_runs = pq.read_table(store.root / RUNS_FILE).to_pylist() if (store.root / RUNS_FILE).exists() else []
        for old in pq.read_table(old_eps).to_pylist():
            eid = old["episode_id"]
            if eid in rows:
                continue
            if old["raw_dir"] == str(ds_dir):
                shutil.rmtree(store.episode_dir(eid), ignore_errors=True)
            elif (store.episode_dir(eid) / EPISODE_META).exists():
                rows[eid] = old
                runs[eid] = [r for r in old_runs if r["episode_id"] == eid]
    order = sorted(rows)
    atomic_write_parquet(store.root / EPISODES_FILE, pa.Table.from_pylist([rows[e] for e in order], schema=EPISODE_TABLE_SCHEMA))
    atomic_write_parquet(store.root / RUNS_FILE, pa.Table.from_pylist([r for e in order for r in runs[e]], schema=RUN_TABLE_SCHEMA))
    segments = merge_segments(pa.Table.from_pylist(labels, schema=LABEL_SCHEMA))
    old_seg = store.segments()
    if old_seg is not None:
        keep = old_seg.filter(pc.is_in(old_seg.column("episode_id"), pa.array(sorted(set(rows) - set(records)), pa.string())))
        segments = pa.concat_tables([keep.cast(segments.schema), segments]).sort_by(
            [("episode_id", "ascending"), ("run", "ascending"), ("first_step", "ascending"), ("last_step", "ascending")])
    atomic_write_parquet(store.root / SEGMENTS_FILE, segments)
    store.write_rejects(STAGE, rejects)
    return segments.num_rows
