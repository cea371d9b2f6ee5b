"""Label Studio, both ways: annotation tasks out of a store, video timeline-label exports back in.

Supported export shape (Label Studio "JSON" export of a project using the config from
``label_config()``): a list of tasks; each task has ``data.episode_id`` (written by
``export_tasks``) and ``annotations``; each annotation has ``completed_by`` (an id or a user
object with ``email``) and ``result``. A behaviour is a ``timelinelabels`` result
(``value.ranges = [{"start": f0, "end": f1}, ...]``, 1-based inclusive frame numbers of the video)
and its command is the ``textarea`` result with the same region ``id`` (``value.text``, a list of
lines, joined with a space). Cancelled annotations are skipped. Each level is validated with the
pydantic models of ``labels.models``: a malformed item is a reject naming its field, the rest is read.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pyarrow as pa
from pydantic import BaseModel, ValidationError

from ..errors import InputError, RejectError, UsageError
from ..schema import Reason, Reject
from ..store import Store, atomic_write_bytes, atomic_write_json
from .input import LABEL_INPUT_SCHEMA, STAGE
from .models import LSAnnotation, LSRange, LSResult, LSTask, LSText, LSTimeline, problem

M = TypeVar("M", bound=BaseModel)

TIMELINE = "timelinelabels"
TEXTAREA = "textarea"
VIDEO_NAME = "video"
LABEL_NAME = "behaviour"
TEXT_NAME = "instruction"


def label_config(fps: float) -> str:
    """The labeling interface: one timeline track of behaviours, a free-text command per region."""
    return (
        "<View>\n"
        f'  <Video name="{VIDEO_NAME}" value="$video" frameRate="{fps:g}" timelineHeight="120"/>\n'
        f'  <TimelineLabels name="{LABEL_NAME}" toName="{VIDEO_NAME}">\n'
        '    <Label value="behaviour"/>\n'
        "  </TimelineLabels>\n"
        f'  <TextArea name="{TEXT_NAME}" toName="{VIDEO_NAME}" perRegion="true" editable="true" '
        'placeholder="command, e.g. push the red star to the top left corner" rows="1"/>\n'
        "</View>\n"
    )


def _name(raw: Any, key: str, index: int) -> Any:
    """How a record is called in a reject: its id when it has a usable one, else its position."""
    value = raw.get(key) if isinstance(raw, dict) else None
    return value if isinstance(value, (int, str)) and not isinstance(value, bool) else f"#{index}"


class _Export:
    """The labels and rejects of one export, filled item by item (each level validated on its own)."""

    def __init__(self, path: Path):
        self.path = str(path)
        self.rows: dict[str, list[Any]] = {name: [] for name in LABEL_INPUT_SCHEMA.names}
        self.rejects: list[Reject] = []

    def reject(self, record: str, reason: Reason, message: str) -> None:
        self.rejects.append(Reject(STAGE, self.path, record, reason.value, message))

    def check(self, model: type[M], raw: Any, record: str, prefix: str, reason: Reason = Reason.BAD_LABEL) -> M | None:
        try:
            return model.model_validate(raw)
        except ValidationError as exc:
            self.reject(record, reason, problem(exc, prefix)[1])
            return None

    def add(self, episode: str, rng: LSRange, text: str | None, annotator: str | None, label_id: str) -> None:
        r = self.rows
        r["episode_id"].append(episode)
        r["start"].append(rng.start - 1.0)  # 1-based inclusive frame numbers -> 0-based
        r["end"].append(rng.end - 1.0)
        r["unit"].append("frame")
        r["instruction_raw"].append(text)
        r["annotator"].append(annotator)
        r["label_id"].append(label_id)
        r["source_file"].append(self.path)
        r["source_row"].append(len(r["source_row"]))

    def task(self, raw: Any, t: int) -> None:
        tid = _name(raw, "id", t)
        task = self.check(LSTask, raw, f"task {tid}", f"[{t}]")
        if task is None:
            return
        for a, raw_annotation in enumerate(task.annotations or []):
            aid = _name(raw_annotation, "id", a)
            where = f"task {tid} annotation {aid}"
            path = f"[{t}].annotations[{a}]"
            annotation = self.check(LSAnnotation, raw_annotation, where, path)
            if annotation is not None and not annotation.was_cancelled:
                self.annotation(task, annotation, where, path, f"{tid}/{aid}")

    def annotation(self, task: LSTask, annotation: LSAnnotation, where: str, path: str, label_prefix: str) -> None:
        results = [(i, self.check(LSResult, raw, f"{where} result {_name(raw, 'id', i)}", f"{path}.result[{i}]"))
                   for i, raw in enumerate(annotation.result or [])]
        episode = task.data.episode_id if task.data is not None else None
        texts: dict[Any, str | None] = {}
        for i, res in results:
            if res is not None and res.type == TEXTAREA and res.id is not None:
                text = self.check(LSText, res.value, f"{where} result {res.id}", f"{path}.result[{i}].value")
                texts[res.id] = text.joined() if text is not None else None
        for i, res in results:
            if res is None or res.type != TIMELINE:
                continue
            record = f"{where} region {res.id}"
            if episode is None:
                self.reject(record, Reason.UNKNOWN_EPISODE,
                            "task has no data.episode_id (export tasks with `ltdata labels export-tasks`)")
                continue
            timeline = self.check(LSTimeline, res.value, record, f"{path}.result[{i}].value")
            for k, raw_range in enumerate(timeline.ranges if timeline is not None else []):
                rng = self.check(LSRange, raw_range, record, f"{path}.result[{i}].value.ranges[{k}]", Reason.BAD_RANGE)
                if rng is not None:
                    self.add(episode, rng, texts.get(res.id), annotation.completed_by,
                             f"{label_prefix}/{res.id}")


def read_export(path: Path) -> tuple[pa.Table, list[Reject]]:
    """A Label Studio JSON export -> labels (frame unit, 0-based) and per-item rejects (file, record, field)."""
    try:
        tasks = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:  # RecursionError: absurdly deep nesting
        raise RejectError(STAGE, str(path), "", Reason.UNREADABLE, f"not a JSON export: {exc}") from None
    if not isinstance(tasks, list):
        raise RejectError(STAGE, str(path), "", Reason.BAD_LABEL,
                          f"top level is {type(tasks).__name__}; a Label Studio JSON export is a list of tasks")
    export = _Export(path)
    for t, raw in enumerate(tasks):
        export.task(raw, t)
    return pa.Table.from_pydict(export.rows, schema=LABEL_INPUT_SCHEMA), export.rejects


def _video_fps(store: Store, episode_id: str, camera: str) -> float:
    t = store.frames(episode_id, camera).column("video_time_s").to_numpy()
    return float((t.size - 1) / t[-1]) if t.size > 1 and t[-1] > 0 else 30.0


def export_tasks(store: Store, out: Path, *, url_prefix: str = "", relative_to: Path | None = None) -> dict[str, Any]:
    """One task per collect episode pointing at its primary video, plus the labeling config.

    Writes ``out`` (the tasks JSON to import into Label Studio) and ``<out stem>.label_config.xml``.
    The video URL is ``url_prefix + path`` (path relative to ``relative_to`` when given), e.g.
    ``--url-prefix "/data/local-files/?d=" --relative-to $LOCAL_FILES_DOCUMENT_ROOT``.
    """
    episodes = store.episodes().select(["episode_id", "primary_camera", "duration_s"]).to_pylist()
    if not episodes:
        raise InputError(f"{store.root}: the store has no episodes to label")
    tasks, rates = [], []
    for ep in episodes:
        src = store.frame_source(ep["episode_id"], ep["primary_camera"])
        if src.kind != "video":
            raise InputError(f"{store.root}: episode {ep['episode_id']} has no video for camera {ep['primary_camera']} "
                              "(Label Studio labels videos)")
        video = Path(src.path)
        if relative_to is not None:
            try:
                video = video.resolve().relative_to(Path(relative_to).resolve())
            except ValueError:
                raise UsageError(f"{src.path}: not under --relative-to {relative_to}") from None
        fps = _video_fps(store, ep["episode_id"], ep["primary_camera"])
        rates.append(fps)
        tasks.append({"data": {"video": f"{url_prefix}{video.as_posix()}", "episode_id": ep["episode_id"],
                               "camera": ep["primary_camera"], "fps": round(fps, 6), "duration_s": ep["duration_s"]}})
    fps = float(np.median(rates))
    if max(rates) - min(rates) > 0.01 * fps:
        raise InputError(f"{store.root}: primary videos have different frame rates "
                         f"({min(rates):.3f}-{max(rates):.3f} fps); one Label Studio project needs one frameRate")
    atomic_write_json(out, tasks)
    config = out.with_name(f"{out.stem}.label_config.xml")
    atomic_write_bytes(config, label_config(fps).encode())
    return {"tasks": len(tasks), "out": str(out), "label_config": str(config), "fps": fps}
