"""Label Studio both ways: export-tasks from a store, and a realistic timeline-labels JSON export back in."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.config import LabelsConfig, Pipeline
from ltdata.labels.label_studio import read_export
from ltdata.labels.synthetic import write_labels
from ltdata.stages.relabel_join import relabel_join
from ltdata.store import Store

# The shape of a Label Studio 1.x "JSON" export for a Video + TimelineLabels + per-region TextArea
# project (two annotators on task 1, a cancelled annotation, a region without text, a task of an
# episode that is not in the store, a region with two ranges).
EXPORT = """[
  {"id": 1, "data": {"video": "/data/local-files/?d=raw/ep0000/main.mp4", "episode_id": "ep0000", "fps": 30.0},
   "annotations": [
     {"id": 11, "completed_by": {"id": 3, "email": "ann@example.com", "first_name": "", "last_name": ""},
      "result": [
        {"value": {"ranges": [{"start": 31, "end": 121}], "timelinelabels": ["behaviour"]},
         "id": "r1a", "from_name": "behaviour", "to_name": "video", "type": "timelinelabels", "origin": "manual"},
        {"value": {"text": ["push the “red star” up!"]}, "id": "r1a", "from_name": "instruction", "to_name": "video",
         "type": "textarea", "origin": "manual"},
        {"value": {"ranges": [{"start": 60, "end": 150}, {"start": 200, "end": 260}], "timelinelabels": ["behaviour"]},
         "id": "r1b", "from_name": "behaviour", "to_name": "video", "type": "timelinelabels", "origin": "manual"},
        {"value": {"text": ["move the blue", "cube left"]}, "id": "r1b", "from_name": "instruction", "to_name": "video",
         "type": "textarea", "origin": "manual"},
        {"value": {"ranges": [{"start": 10, "end": 40}], "timelinelabels": ["behaviour"]},
         "id": "r1c", "from_name": "behaviour", "to_name": "video", "type": "timelinelabels", "origin": "manual"}
      ],
      "was_cancelled": false, "ground_truth": false, "created_at": "2024-05-02T10:11:12.000000Z",
      "updated_at": "2024-05-02T10:15:00.000000Z", "lead_time": 512.3, "task": 1, "project": 7,
      "parent_prediction": null},
     {"id": 12, "completed_by": 5,
      "result": [
        {"value": {"ranges": [{"start": 31, "end": 121}], "timelinelabels": ["behaviour"]},
         "id": "q9", "from_name": "behaviour", "to_name": "video", "type": "timelinelabels", "origin": "manual"},
        {"value": {"text": ["push the red star up"]}, "id": "q9", "from_name": "instruction", "to_name": "video",
         "type": "textarea", "origin": "manual"}
      ],
      "was_cancelled": false, "ground_truth": false, "created_at": "2024-05-03T09:00:00.000000Z", "lead_time": 300.0,
      "task": 1},
     {"id": 13, "completed_by": 6, "result": [
        {"value": {"ranges": [{"start": 1, "end": 300}], "timelinelabels": ["behaviour"]},
         "id": "zz", "from_name": "behaviour", "to_name": "video", "type": "timelinelabels"}],
      "was_cancelled": true, "task": 1}
   ],
   "predictions": [], "meta": {}, "created_at": "2024-05-01T08:00:00.000000Z",
   "updated_at": "2024-05-03T09:00:00.000000Z",
   "inner_id": 1, "total_annotations": 3, "cancelled_annotations": 1, "total_predictions": 0, "project": 7},
  {"id": 2, "data": {"video": "/data/local-files/?d=raw/old/main.mp4", "episode_id": "not-ingested"},
   "annotations": [{"id": 21, "completed_by": 3, "result": [
        {"value": {"ranges": [{"start": 5, "end": 90}], "timelinelabels": ["behaviour"]},
         "id": "x1", "from_name": "behaviour", "to_name": "video", "type": "timelinelabels"},
        {"value": {"text": ["slide the green star down"]}, "id": "x1", "from_name": "instruction", "to_name": "video",
         "type": "textarea"}],
     "was_cancelled": false, "task": 2}],
   "predictions": [], "project": 7}
]
"""


def test_read_export_shape(tmp_path):
    path = tmp_path / "export.json"
    path.write_text(EXPORT, encoding="utf-8")
    labels, rejects = read_export(path)
    assert not rejects
    rows = labels.to_pylist()
    assert len(rows) == 6  # r1a, r1b x2 ranges, r1c, q9, x1; the cancelled annotation is skipped
    first = rows[0]
    assert (first["start"], first["end"], first["unit"]) == (30.0, 120.0, "frame")  # 1-based -> 0-based
    assert first["annotator"] == "ann@example.com" and first["label_id"] == "1/11/r1a"
    assert rows[1]["instruction_raw"] == "move the blue cube left" and rows[2]["start"] == 199.0
    assert rows[3]["instruction_raw"] is None
    assert rows[4]["annotator"] == "5"


def test_import_joins_with_rejects(base_store, tmp_path):
    store_dir = tmp_path / "store"
    shutil.copytree(base_store, store_dir)
    path = tmp_path / "export.json"
    path.write_text(EXPORT, encoding="utf-8")
    report = relabel_join(store_dir, [path], Pipeline(labels=LabelsConfig()))
    reasons = sorted((r.record, r.reason) for r in report.rejects)
    assert reasons == [("row 3 (1/11/r1c)", "empty_text"), ("row 5 (2/21/x1)", "unknown_episode")]
    seg = Store.open(store_dir).segments().to_pylist()
    red = [s for s in seg if s["instruction"] == "push the red star up"]
    assert red and all(s["count"] == 2 for s in red)  # two annotators, same frames and cleaned text
    assert {s["annotator"] for s in red} == {"ann@example.com"}  # the first in file order is kept
    # the same behaviour as a native frame-unit label lands on the same steps
    native = write_labels(tmp_path / "n.csv", pa.table({"episode_id": ["ep0000"], "start_frame": [30],
                                                         "end_frame": [120], "instruction": ["push the red star up"]}))
    relabel_join(store_dir, [native], Pipeline(labels=LabelsConfig()))
    pieces = pq.read_table(store_dir / "segment_labels.parquet").to_pylist()
    ranges = {}
    for p in pieces:
        if p["instruction"] == "push the red star up":
            ranges.setdefault(Path(p["source_file"]).name, set()).add((p["run"], p["first_step"], p["last_step"]))
    assert ranges["n.csv"] == ranges["export.json"]


def test_export_tasks_then_import_roundtrip(base_store, tmp_path):
    out = tmp_path / "tasks.json"
    raw_root = Path(Store.open(base_store).frame_source("ep0000", "main").path).parents[2]
    res = CliRunner().invoke(app, ["labels", "export-tasks", str(base_store), "--out", str(out),
                                   "--url-prefix", "/data/local-files/?d=", "--relative-to", str(raw_root)])
    assert res.exit_code == 0, res.output
    tasks = json.loads(out.read_text())
    store = Store.open(base_store)
    assert [t["data"]["episode_id"] for t in tasks] == store.episode_ids()
    videos = [t["data"]["video"] for t in tasks]
    assert all(v.startswith("/data/local-files/?d=") and v.endswith("main.mp4") for v in videos)
    config = out.with_name("tasks.label_config.xml").read_text()
    assert 'frameRate="30"' in config and 'perRegion="true"' in config and "<TimelineLabels" in config
    # what Label Studio would export after an annotator labeled those tasks
    for i, task in enumerate(tasks):
        task["id"] = i + 1
        task["annotations"] = [{"id": 100 + i, "completed_by": 1, "was_cancelled": False, "result": [
            {"id": f"reg{i}", "type": "timelinelabels", "from_name": "behaviour", "to_name": "video",
             "value": {"ranges": [{"start": 41, "end": 161}], "timelinelabels": ["behaviour"]}},
            {"id": f"reg{i}", "type": "textarea", "from_name": "instruction", "to_name": "video",
             "value": {"text": [f"push block {i} left"]}}]}]
    export = tmp_path / "export.json"
    export.write_text(json.dumps(tasks))
    store_dir = tmp_path / "store"
    shutil.copytree(base_store, store_dir)
    report = relabel_join(store_dir, [export], Pipeline(labels=LabelsConfig()))
    assert not report.rejects
    seg = Store.open(store_dir).segments()
    assert set(seg.column("episode_id").to_pylist()) == set(store.episode_ids())


def test_bad_export_is_a_file_reject(tmp_path, base_store):
    store_dir = tmp_path / "store"
    shutil.copytree(base_store, store_dir)
    bad = tmp_path / "bad.json"
    bad.write_text('{"not": "a list"}')
    report = relabel_join(store_dir, [bad, tmp_path / "missing.csv"], Pipeline(labels=LabelsConfig()))
    assert sorted(r.reason for r in report.rejects) == ["bad_label", "missing_file"]  # JSON, but not an export
