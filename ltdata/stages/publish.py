"""`ltdata publish`: the store's synced steps (+ segments) -> a training dataset (LeRobot v3.0 or RLDS).

Plan: one output episode per labeled segment (layout ``segments``, task = the cleaned
instruction) or per synced run (layout ``collect``, task = ``schema.LEROBOT_COLLECT_TASK``, the
run's labeled segments recorded in the sidecar). Splits go by collect episode: a stable hash of
the store episode id against ``validation_share``, so overlapping segments never straddle the
split and appending never moves an episode. Train episodes come first.

Run: one task per store episode (``publish_worker``, run by the executor's ``map_ordered``):
decode each camera once and feed every output episode's sink (LeRobot: encoded mp4 pieces, one
per camera and lane of episodes that do not overlap; RLDS: one serialized episode record, so the
costly work runs in the workers for both). Merge: the parent hands the results, in plan order, to
the format's writer, so the output is the same for any ``--workers``. Report: built once.

Files: everything happens in ``.<out>.partial/`` beside the output; finished store episodes
are kept there (keyed by a fingerprint), so a killed publish resumes where it stopped; the
finished dataset is renamed into place. One publish writes an output at a time: the lock
``.<out>.lock`` beside it is held from the first check to the final rename. Episodes whose frames
cannot be decoded, or whose values are not finite float32 (``non_finite``), are rejected (store
rejects, stage ``publish``); the rest is published.
"""

from __future__ import annotations

import errno
import hashlib
import os
import shutil
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from .. import schema
from ..config import Pipeline
from ..errors import InputError, LtdataError, OutputError, StrictError, UsageError
from ..executor import Executor, LocalExecutor
from ..formats import lerobot as lerobot_fmt
from ..formats.base import Format
from ..formats.plan import Job, PlannedEpisode, PublishedEpisode, VideoCodec
from ..formats.registry import get_format
from ..ids import check_id, id_problem, safe_child
from ..locks import exclusive_lock
from ..progress import Progress, report
from ..schema import Reason, Reject, Stage
from ..store import Store, fingerprint, new_tmp_dir, replace_dir
from .publish_worker import SourceResult, SourceTask, lost, publish_source

STAGE = Stage.PUBLISH
PARTIAL_SUFFIX = ".partial"
# Write failures of the output's file system (full, quota, read-only, file too large, I/O): one clear error.
WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG, errno.EIO)
SPLIT_RULE = "blake2b-64(store episode id) / 2**64 < validation_share -> validation"
# Splits go by collect episode, so few of them give a coarse share: warn past this distance from the asked one.
SPLIT_SHARE_TOLERANCE = 0.1


# ---------------------------------------------------------------------------- the plan


def split_of(episode_id: str, validation_share: float) -> str:
    """Stable split of a collect episode: blake2b(id) as a fraction of 2**64 against the share."""
    h = int.from_bytes(hashlib.blake2b(episode_id.encode(), digest_size=8).digest(), "big") / 2**64
    return "validation" if h < validation_share else "train"


def plan_episodes(store: Store, layout: str, validation_share: float) -> tuple[list[PlannedEpisode], list[Reject]]:
    """Output episodes in dataset order (train first, then by source, run, steps) + rejects."""
    runs = {(r["episode_id"], r["run"]): r["n_steps"] for r in store.runs().to_pylist()}
    segments = store.segments()
    if layout == "segments":
        if segments is None:
            raise InputError(f"{store.root}: no segments.parquet; run `ltdata relabel-join` first, "
                             "or publish whole runs with --layout collect")
        planned, rejects = _plan_segments(store, segments.to_pylist(), runs, validation_share)
    elif layout == "collect":
        planned, rejects = _plan_runs(segments.to_pylist() if segments is not None else [], runs, validation_share), []
    else:
        raise UsageError(f"unknown layout {layout!r}; choose segments or collect")
    planned.sort(key=lambda p: (p.split != "train", p.source, p.run, p.first_step, p.last_step, p.key))
    return planned, rejects


def _plan_segments(store: Store, segments: list[dict[str, Any]], runs: dict[tuple[str, int], int],
                   validation_share: float) -> tuple[list[PlannedEpisode], list[Reject]]:
    """One output episode per labeled segment that fits its run and has an instruction."""
    seg_file = str(store.segments_path)
    rejects: list[Reject] = []
    planned: list[PlannedEpisode] = []
    for s in segments:
        where = s["segment_id"]
        n_run = runs.get((s["episode_id"], s["run"]))
        if n_run is None:
            rejects.append(Reject(STAGE, seg_file, where, Reason.STORE_MISMATCH.value,
                                  f"episode {s['episode_id']!r} run {s['run']} is not in the store"))
            continue
        if not 0 <= s["first_step"] <= s["last_step"] < n_run:
            rejects.append(Reject(STAGE, seg_file, where, Reason.STORE_MISMATCH.value,
                                  f"steps {s['first_step']}..{s['last_step']} outside run {s['run']} "
                                  f"of {s['episode_id']!r} (0..{n_run - 1})"))
            continue
        if not (s["instruction"] or "").strip():
            rejects.append(Reject(STAGE, seg_file, where, Reason.EMPTY_TEXT.value, "instruction is empty"))
            continue
        prov = {"segment_id": s["segment_id"], "instruction_raw": s["instruction_raw"], "label_id": s["label_id"],
                "annotator": s["annotator"], "label_file": s["source_file"], "label_row": s["source_row"]}
        planned.append(PlannedEpisode(s["segment_id"], s["episode_id"], s["run"], s["first_step"], s["last_step"],
                                      s["instruction"], split_of(s["episode_id"], validation_share), prov))
    return planned, rejects


def _plan_runs(segments: list[dict[str, Any]], runs: dict[tuple[str, int], int],
               validation_share: float) -> list[PlannedEpisode]:
    """One output episode per synced run, its labeled segments in the provenance."""
    by_run: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for s in segments:
        by_run.setdefault((s["episode_id"], s["run"]), []).append(
            {"segment_id": s["segment_id"], "first_frame": s["first_step"], "last_frame": s["last_step"],
             "instruction": s["instruction"]})
    planned = []
    for (eid, run), n in runs.items():
        labeled = sorted(by_run.get((eid, run), []),
                         key=lambda d: (d["first_frame"], d["last_frame"], d["segment_id"]))
        planned.append(PlannedEpisode(f"{eid}:run{run}", eid, run, 0, n - 1, schema.LEROBOT_COLLECT_TASK,
                                      split_of(eid, validation_share), {"segments": labeled}))
    return planned


def _safe_sources(planned: list[PlannedEpisode], store: Store) -> tuple[list[PlannedEpisode], list[Reject]]:
    """Store episode ids become work-folder names: an id outside the id rule (an old store) is rejected."""
    keep, rejects = [], []
    for p in planned:
        problem = id_problem(p.source)
        if problem is None:
            keep.append(p)
        else:
            rejects.append(Reject(STAGE, str(store.episodes_path), p.key, Reason.INVALID_ID.value,
                                  f"store episode id {problem}"))
    return keep, rejects


def _job(store: Store, pipeline: Pipeline, sources: list[str]) -> Job:
    rate = store.info().control_rate_hz
    if float(rate) != int(rate):
        raise InputError(f"{store.root}: control rate {rate} Hz is not an integer; LeRobot datasets need an integer "
                         "fps (re-ingest with an integer --control-rate)")
    eps = {r["episode_id"]: r for r in store.episodes().to_pylist()}
    cameras = tuple(eps[sources[0]]["cameras"]) if sources else ()
    for cam in cameras:  # camera names become video folders and file names
        try:
            check_id(cam, "camera name")
        except LtdataError as exc:
            raise InputError(f"{store.root}: episode {sources[0]!r}: {exc}") from None
    extras: set[str] | None = None
    for eid in sources:
        cols = {c[len("extra."):] for c in pq.read_schema(store.steps_path(eid)).names if c.startswith("extra.")}
        extras = cols if extras is None else extras & cols
    for eid in sources:
        missing = set(cameras) - set(eps[eid]["cameras"])
        if missing:
            raise InputError(f"{store.root}: episode {eid!r} lacks camera(s) {sorted(missing)} that others have")
    cfg = pipeline.publish
    return Job(
        fps=int(rate), robot_type=pipeline.robot_type, cameras=cameras, extras=tuple(sorted(extras or ())),
        width=cfg.image_width or pipeline.output.image_width, height=cfg.image_height or pipeline.output.image_height,
        interpolation=cfg.interpolation,
        codec=VideoCodec(cfg.codec, cfg.crf, cfg.g, cfg.preset, cfg.pix_fmt),
        chunks_size=cfg.chunks_size, data_files_size_in_mb=cfg.data_files_size_in_mb,
        video_files_size_in_mb=cfg.video_files_size_in_mb,
    )


@dataclass
class _Plan:
    """Everything decided before any work: what to publish, from which store episodes, with what fingerprint."""

    fmt: str
    format: Format
    layout: str
    planned: list[PlannedEpisode]
    rejects: list[Reject]
    sources: list[str]  # store episodes with output episodes, in task order
    job: Job
    settings: dict[str, Any]  # the format's, as they enter the fingerprints
    store_fps: dict[str, str]  # store episode -> its fingerprint
    info: dict[str, Any] = field(default_factory=dict)  # the dataset's ltdata info (its fingerprint included)


def _plan(store: Store, out: Path, pipeline: Pipeline, fmt: str, format_: Format, append: bool, strict: bool) -> _Plan:
    """The output episodes (less those an appended dataset holds), the job and the dataset's fingerprint."""
    cfg = pipeline.publish
    planned, rejects = plan_episodes(store, cfg.layout, cfg.validation_share)
    planned, unsafe = _safe_sources(planned, store)
    rejects += unsafe
    if append:
        if not format_.is_dataset(out):
            raise InputError(f"{out}: --append needs an existing {fmt} dataset there")
        have = format_.published_keys(out)
        planned = [p for p in planned if p.key not in have]
    elif out.exists() and any(out.iterdir()) and not format_.is_dataset(out):
        raise InputError(f"{out}: exists and is not a {fmt} dataset; refusing to replace it")
    if strict and rejects:
        raise StrictError(f"--strict: {rejects[0]}")
    sources = sorted({p.source for p in planned}, key=lambda e: (split_of(e, cfg.validation_share) != "train", e))
    job = _job(store, pipeline, sources)
    own = format_.settings()
    settings = {"format_settings": own} if own else {}  # none: the fingerprints of formats without settings
    store_fps = {r["episode_id"]: r["fingerprint"] for r in store.episodes().to_pylist()}
    plan = _Plan(fmt, format_, cfg.layout, planned, rejects, sources, job, settings, store_fps)
    cleaning = store.text_cleaning()  # what relabel-join cleaned the instructions with (None: not recorded)
    ds_fp = fingerprint({"job": asdict(job), "publish": asdict(cfg), "format": fmt, **settings,
                         **({"text_cleaning": cleaning} if cleaning else {})},
                        [f"{e}:{store_fps[e]}" for e in sorted(store_fps)] + [p.key for p in planned])
    plan.info = {"ltdata_fingerprint": ds_fp, "format": fmt, "layout": cfg.layout, "store": str(store.root),
                 "validation_share": cfg.validation_share, "job": asdict(job),
                 "collect_task": schema.LEROBOT_COLLECT_TASK, "split_rule": SPLIT_RULE}
    if cleaning:  # trainers copy it into checkpoints, so live commands are cleaned like the labels
        plan.info["text_cleaning"] = cleaning
    return plan


def _tasks(store: Store, plan: _Plan, partial: Path) -> list[SourceTask]:
    """One task per store episode: its output episodes and a fingerprint of what they depend on."""
    by_source: dict[str, list[PlannedEpisode]] = {}
    for p in plan.planned:
        by_source.setdefault(p.source, []).append(p)
    tasks = []
    for eid in plan.sources:
        eps = tuple(by_source[eid])
        fp = fingerprint({"job": asdict(plan.job), "format": plan.fmt, "episodes": [asdict(p) for p in eps],
                          **plan.settings}, [plan.store_fps[eid]])
        tasks.append(SourceTask(store.root, eid, eps, plan.job, plan.format, safe_child(partial / "pieces", eid), fp))
    return tasks


# ---------------------------------------------------------------------------- the stage


@dataclass
class PublishReport:
    out: Path
    format: str
    layout: str
    episodes: int
    frames: int
    tasks: int
    splits: dict[str, int]
    new_episodes: int
    resumed_sources: int
    up_to_date: bool
    rejects: list[Reject]
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        d = asdict(self)
        d["out"] = str(self.out)
        d["rejects"] = len(self.rejects)
        return d


@dataclass
class _Counts:
    """What the run phase did: output episodes made, store episodes resumed from the work folder."""

    new: int = 0
    resumed: int = 0


def publish(
    store_dir: str | Path,
    out: str | Path,
    pipeline: Pipeline,
    *,
    fmt: str = "lerobot",
    append: bool = False,
    executor: Executor | None = None,
    strict: bool = False,
    progress: Progress | None = None,
) -> PublishReport:
    """Publish the store at `store_dir` as a dataset at `out` (see the module docstring).

    Holds the output's lock (``.<out>.lock`` beside it) from the first look at `out` to the final
    rename, so a second publish into the same `out` is refused (LockedError) instead of racing it."""
    store = Store.open(store_dir)
    out = Path(out).resolve()
    format_ = get_format(fmt).bind(pipeline, store)
    if not 0.0 <= pipeline.publish.validation_share < 1.0:
        raise UsageError(f"publish.validation_share {pipeline.publish.validation_share} must be in [0, 1)")
    check_output_folder(out)
    executor = executor or LocalExecutor(1)
    executor.check_paths([store.root], [out])  # workers read the store, write beside `out` (its partial folder)
    with exclusive_lock(out, "dataset", beside=True):
        try:
            return _publish(store, out, pipeline, fmt, format_, append, executor, strict, progress)
        except OSError as exc:
            if exc.errno not in WRITE_ERRNOS:
                raise
            where = f" ({exc.filename})" if exc.filename else ""
            raise OutputError(f"{out}: cannot write the dataset: {os.strerror(exc.errno)}{where}; nothing was replaced "
                              "(the work so far is kept for a resume)") from None


def _publish(store: Store, out: Path, pipeline: Pipeline, fmt: str, format_: Format, append: bool,
             executor: Executor, strict: bool, progress: Progress | None) -> PublishReport:
    """Phases: plan, (up to date: reuse), run the tasks and merge their results into the dataset, report."""
    plan = _plan(store, out, pipeline, fmt, format_, append, strict)
    counts = _Counts()
    same = not append and format_.fingerprint(out) == plan.info["ltdata_fingerprint"]
    up_to_date = same or (append and not plan.planned)
    if up_to_date:
        summary = format_.summary(out)
    else:
        partial = out.with_name(f".{out.name}{PARTIAL_SUFFIX}")
        results = executor.map_ordered(publish_source, _tasks(store, plan, partial), on_failure=lost)
        summary = _merge(store, out, partial, plan, results, counts, append, strict, progress)
    return PublishReport(out, fmt, plan.layout, summary["episodes"], summary["frames"], summary["tasks"],
                         summary["splits"], counts.new, counts.resumed, up_to_date, plan.rejects,
                         split_warnings(summary["splits"], pipeline.publish.validation_share))


def split_warnings(splits: dict[str, int], asked: float) -> list[str]:
    """A warning when the realised validation share of the episodes is far from the asked one (the split
    goes by collect episode: a store of two collect episodes has shares 0, 1/2 or 1 whatever is asked)."""
    total = sum(splits.values())
    val = splits.get("validation", 0) + splits.get("val", 0)  # RLDS names it "val" (formats/rlds/spec.py)
    if not total or abs(val / total - asked) <= SPLIT_SHARE_TOLERANCE:
        return []
    return [f"validation holds {val} of {total} episodes ({val / total:.0%}) but publish.validation_share is "
            f"{asked:g}: the split goes by collect episode, so few collect episodes give a coarse share "
            "(collect more, or choose another share)"]


def _merge(store: Store, out: Path, partial: Path, plan: _Plan, results: Iterator[SourceResult], counts: _Counts,
           append: bool, strict: bool, progress: Progress | None) -> dict[str, Any]:
    """The results, in plan order, through the format's writer into ``partial/dataset``, renamed to `out`."""
    rejects = plan.rejects

    def episodes() -> Iterator[PublishedEpisode]:
        for i, res in enumerate(results):
            rejects.extend(res.rejects)
            if strict and res.rejects:
                raise StrictError(f"--strict: {res.rejects[0]}")
            counts.resumed += res.resumed
            counts.new += len(res.episodes)
            report(progress, "publish", done=i + 1, total=len(plan.sources))
            yield from res.episodes

    root = partial / "dataset"
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    summary = plan.format.write(root, plan.job, episodes(), plan.info, out if append else None)
    if summary["episodes"] == 0:
        shutil.rmtree(partial, ignore_errors=True)
        first = f" (first: {rejects[0]})" if rejects else ""
        raise InputError(f"{store.root}: nothing to publish: every planned episode was rejected{first}")
    replace_dir(root, out)
    shutil.rmtree(partial, ignore_errors=True)
    store.write_rejects(STAGE, rejects)
    return summary


def check_output_folder(out: Path) -> None:
    """`out` (a dataset folder to write) and its nearest existing ancestor must be folders, not files."""
    for path in (out, *out.parents):
        if path.exists():
            if not path.is_dir():
                raise OutputError(f"{path}: is a file, not a folder; --out names the dataset folder to write")
            return


def merge_datasets(sources: list[Path], out: str | Path) -> dict[str, Any]:
    """`ltdata merge`: LeRobot datasets merged (``lerobot.merge``) in a temporary folder beside `out`, then
    renamed into place, under `out`'s lock (the one publish takes). `out` must not exist or be empty."""
    if len(sources) < 2:
        raise UsageError("merge needs at least two datasets")
    out = Path(out).resolve()
    check_output_folder(out)
    with exclusive_lock(out, "dataset", beside=True):
        if out.exists() and any(out.iterdir()):
            raise OutputError(f"{out}: exists and is not empty")
        tmp = new_tmp_dir(out.parent, out.name)
        try:
            summary = lerobot_fmt.merge([Path(p) for p in sources], tmp)
            replace_dir(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return summary
