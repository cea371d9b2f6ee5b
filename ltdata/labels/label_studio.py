"""Label Studio, both ways: annotation tasks out of a store, video timeline-label exports back in.

Supported export shape (Label Studio "JSON" export of a project using the config from
``label_config()``): a list of tasks; each task has ``data.episode_id`` (written by
``export_tasks``) and ``annotations``; each annotation has ``completed_by`` (an id or a user
object with ``email``) and ``result``. A behaviour is a ``timelinelabels`` result
(``value.ranges = [{"start": f0, "end": f1}, ...]``, 1-based inclusive frame numbers of the video)
and its command is the ``textarea`` result with the same region ``id`` (``value.text``, a list of
lines, joined with a space). Cancelled annotations are skipped.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from ..errors import LtdataError, RejectError
from ..schema import Reason, Reject
from ..store import Store, atomic_write_bytes, atomic_write_json
from .readers import LABEL_INPUT_SCHEMA, STAGE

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


def _annotator(annotation: dict[str, Any]) -> str | None:
    who = annotation.get("completed_by")
    if isinstance(who, dict):
        who = who.get("email") or who.get("id")
    return None if who is None else str(who)


def read_export(path: Path) -> tuple[pa.Table, list[Reject]]:
    """A Label Studio JSON export -> labels (frame unit, 0-based) and per-task rejects."""
    try:
        tasks = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RejectError(STAGE, str(path), "", Reason.UNREADABLE, f"not a JSON export: {exc}") from None
    if not isinstance(tasks, list):
        raise RejectError(STAGE, str(path), "", Reason.UNREADABLE, "expected a list of tasks (Label Studio JSON export)")
    rows: dict[str, list[Any]] = {name: [] for name in LABEL_INPUT_SCHEMA.names}
    rejects: list[Reject] = []
    for t, task in enumerate(tasks):
        if not isinstance(task, dict):
            rejects.append(Reject(STAGE, str(path), f"task #{t}", Reason.UNREADABLE.value, "task is not an object"))
            continue
        task_id = task.get("id", t)
        episode = (task.get("data") or {}).get("episode_id")
        for a, annotation in enumerate(task.get("annotations") or []):
            if annotation.get("was_cancelled"):
                continue
            texts: dict[str, str] = {}
            for item in annotation.get("result") or []:
                if item.get("type") == TEXTAREA and item.get("id") is not None:
                    lines = (item.get("value") or {}).get("text") or []
                    texts[item["id"]] = " ".join(str(x) for x in (lines if isinstance(lines, list) else [lines]))
            for item in annotation.get("result") or []:
                if item.get("type") != TIMELINE:
                    continue
                region = item.get("id")
                record = f"task {task_id} annotation {annotation.get('id', a)} region {region}"
                if episode is None:
                    rejects.append(Reject(STAGE, str(path), record, Reason.UNKNOWN_EPISODE.value,
                                          "task has no data.episode_id (export tasks with `ltdata labels export-tasks`)"))
                    continue
                for r in (item.get("value") or {}).get("ranges") or []:
                    try:
                        start, end = float(r["start"]) - 1.0, float(r["end"]) - 1.0
                    except (KeyError, TypeError, ValueError):
                        rejects.append(Reject(STAGE, str(path), record, Reason.BAD_RANGE.value, f"range {r!r} has no numeric start/end"))
                        continue
                    rows["episode_id"].append(str(episode))
                    rows["start"].append(start)
                    rows["end"].append(end)
                    rows["unit"].append("frame")
                    rows["instruction_raw"].append(texts.get(region))
                    rows["annotator"].append(_annotator(annotation))
                    rows["label_id"].append(f"{task_id}/{annotation.get('id', a)}/{region}")
                    rows["source_file"].append(str(path))
                    rows["source_row"].append(len(rows["source_row"]))
    return pa.Table.from_pydict(rows, schema=LABEL_INPUT_SCHEMA), rejects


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
        raise LtdataError(f"{store.root}: the store has no episodes to label")
    tasks, rates = [], []
    for ep in episodes:
        src = store.frame_source(ep["episode_id"], ep["primary_camera"])
        if src.kind != "video":
            raise LtdataError(f"{store.root}: episode {ep['episode_id']} has no video for camera {ep['primary_camera']} "
                              "(Label Studio labels videos)")
        video = Path(src.path)
        if relative_to is not None:
            try:
                video = video.resolve().relative_to(Path(relative_to).resolve())
            except ValueError:
                raise LtdataError(f"{src.path}: not under --relative-to {relative_to}") from None
        fps = _video_fps(store, ep["episode_id"], ep["primary_camera"])
        rates.append(fps)
        tasks.append({"data": {"video": f"{url_prefix}{video.as_posix()}", "episode_id": ep["episode_id"],
                               "camera": ep["primary_camera"], "fps": round(fps, 6), "duration_s": ep["duration_s"]}})
    fps = float(np.median(rates))
    if max(rates) - min(rates) > 0.01 * fps:
        raise LtdataError(f"{store.root}: primary videos have different frame rates ({min(rates):.3f}-{max(rates):.3f} fps); "
                          "one Label Studio project needs one frameRate")
    atomic_write_json(out, tasks)
    config = out.with_name(f"{out.stem}.label_config.xml")
    atomic_write_bytes(config, label_config(fps).encode())
    return {"tasks": len(tasks), "out": str(out), "label_config": str(config), "fps": fps}
