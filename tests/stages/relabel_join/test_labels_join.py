"""relabel-join against a brute-force reference on ingested synthetic episodes, and every rule."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ltdata.config import LabelsConfig, Pipeline
from ltdata.errors import LtdataError
from ltdata.labels.synthetic import generate_labels, write_labels
from ltdata.labels.timeline import pieces
from ltdata.sources.synthetic import SyntheticSpec, Truth, write_synthetic_episode
from ltdata.stages.ingest import ingest
from ltdata.stages.relabel_join import META_FILE, relabel_join
from ltdata.store import Store
from tests.support.pipelines import small_pipeline


@pytest.fixture(scope="module")
def gap_store(tmp_path_factory) -> Path:
    """One 10 s episode whose camera delivers nothing from 4.0 to 5.0 s: two runs."""
    root = tmp_path_factory.mktemp("gap")
    write_synthetic_episode(root / "raw", SyntheticSpec("gap", duration_s=10.0, camera_dropouts=((4.0, 5.0),), seed=3))
    ingest(root / "raw", root / "store", small_pipeline(), qa_plots=False)
    return root / "store"


def _csv(path: Path, rows: list[dict]) -> Path:
    return write_labels(path, pa.Table.from_pylist(rows))


def _reference(store: Store, eid: str, start: float, end: float, unit: str) -> list[tuple[int, int, int]]:
    """(run, first_step, last_step) per run, straight from the frame and steps tables."""
    frames = store.frames(eid, store.episodes().to_pylist()[0]["primary_camera"])
    vt = frames.column("video_time_s").to_numpy()
    cap = frames.column("capture_ns").to_numpy()
    if unit == "frame":
        f0, f1 = int(np.clip(round(start), 0, vt.size - 1)), int(np.clip(round(end), 0, vt.size - 1))
    else:
        f0 = max(0, int(np.searchsorted(vt, max(start, 0) + 2e-6, side="right")) - 1)
        f1 = max(0, int(np.searchsorted(vt, min(end, vt[-1]) + 2e-6, side="right")) - 1)
    steps = store.steps(eid)
    t = steps.column("time_ns").to_numpy()
    run = steps.column("run").to_numpy()
    step = steps.column("step").to_numpy()
    period = round(1e9 / store.control_rate_hz)
    inside = (t >= cap[f0]) & (t + period <= cap[f1])
    return [(int(r), int(step[inside & (run == r)].min()), int(step[inside & (run == r)].max()))
            for r in np.unique(run[inside])]


def test_matches_reference_on_random_labels(store_dir, tmp_path):
    store = Store.open(store_dir)
    rng = np.random.default_rng(0)
    rows = []
    for eid in store.episode_ids():
        n_frames = store.frames(eid, "main").num_rows
        vt_end = float(store.frames(eid, "main").column("video_time_s").to_numpy()[-1])
        for _ in range(40):
            if rng.random() < 0.5:
                s = float(rng.uniform(0, vt_end - 0.5))
                e = min(vt_end + 0.5, s + float(rng.uniform(0.3, 4)))
                rows.append({"episode_id": eid, "start": s, "end": e, "unit": "s", "instruction": "go"})
            else:
                s = int(rng.integers(0, n_frames - 10))
                e = min(n_frames - 1, s + int(rng.integers(8, 120)))
                rows.append({"episode_id": eid, "start": s, "end": e, "unit": "frame", "instruction": "go"})
    # exact frame times as labels: the boundary case of "the frame on screen at that time"
    vt = store.frames("ep0000", "main").column("video_time_s").to_numpy()
    rows.append({"episode_id": "ep0000", "start": float(vt[45]), "end": float(vt[200]), "unit": "s",
                 "instruction": "edge"})
    labels = _csv(tmp_path / "l.csv", rows)
    report = relabel_join(store_dir, [labels], Pipeline(labels=LabelsConfig(min_steps=1)))
    seg = Store.open(store_dir).segments()
    by_row: dict[int, list] = {}
    for r in pq.read_table(store.root / "segment_labels.parquet").to_pylist():
        by_row.setdefault(r["source_row"], []).append((r["run"], r["first_step"], r["last_step"]))
    rejected = {int(r.record.split()[1]) for r in report.rejects}
    for i, row in enumerate(rows):
        ref = _reference(store, row["episode_id"], row["start"], row["end"], row["unit"])
        if not ref:
            assert i in rejected, f"row {i}: reference has no step but the label was accepted"
        else:
            assert sorted(by_row[i]) == ref, f"row {i} {row}: {by_row.get(i)} != {ref}"
    # step times agree with the steps table
    steps = store.steps("ep0000")
    keys = zip(steps.column("run").to_pylist(), steps.column("step").to_pylist())
    t = dict(zip(keys, steps.column("time_ns").to_pylist()))
    for r in seg.filter(pa.compute.equal(seg.column("episode_id"), "ep0000")).to_pylist():
        assert r["start_ns"] == t[(r["run"], r["first_step"])] and r["end_ns"] == t[(r["run"], r["last_step"])]
        assert r["n_steps"] == r["last_step"] - r["first_step"] + 1


def test_every_reject_reason(store_dir, tmp_path):
    vt_end = Store.open(store_dir).frames("ep0001", "main").column("video_time_s").to_numpy()[-1]
    rows = [
        {"episode_id": "ep0000", "start_s": 1.0, "end_s": 3.0, "instruction": "ok"},
        {"episode_id": "nope", "start_s": 1.0, "end_s": 3.0, "instruction": "unknown"},
        {"episode_id": "ep0000", "start_s": 3.0, "end_s": 3.0, "instruction": "empty range"},
        {"episode_id": "ep0000", "start_s": 3.0, "end_s": 2.0, "instruction": "reversed"},
        {"episode_id": "ep0000", "start_s": 1.0, "end_s": 3.0, "instruction": " ?! … "},
        {"episode_id": "ep0000", "start_s": 2.0, "end_s": 2.1, "instruction": "too short"},
        {"episode_id": "ep0001", "start_s": 8.0, "end_s": float(vt_end) + 5.0, "instruction": "past the end"},
        {"episode_id": "ep0001", "start_s": -3.0, "end_s": 2.0, "instruction": "before the start"},
        {"episode_id": "ep0001", "start_s": float(vt_end) + 0.5, "end_s": float(vt_end) + 0.9,
         "instruction": "after, in tolerance"},
    ]
    report = relabel_join(store_dir, [_csv(tmp_path / "l.csv", rows)], Pipeline(labels=LabelsConfig()))
    reasons = {int(r.record.split()[1]): r.reason for r in report.rejects}
    assert reasons == {1: "unknown_episode", 2: "bad_range", 3: "bad_range", 4: "empty_text", 5: "too_short",
                       6: "outside_episode", 7: "outside_episode", 8: "outside_episode"}
    store = Store.open(store_dir)
    assert store.segments().num_rows == 1
    assert {r.reason for r in store.rejects("relabel-join")} == set(reasons.values())
    assert all(r.file == str((tmp_path / "l.csv").resolve()) for r in report.rejects)


def test_clip_within_tolerance_and_min_steps(store_dir, tmp_path):
    vt_end = float(Store.open(store_dir).frames("ep0001", "main").column("video_time_s").to_numpy()[-1])
    rows = [{"episode_id": "ep0001", "start_s": -0.5, "end_s": 2.0, "instruction": "clipped start"},
            {"episode_id": "ep0001", "start_s": vt_end - 2.0, "end_s": vt_end + 0.5, "instruction": "clipped end"},
            {"episode_id": "ep0001", "start_s": 3.0, "end_s": 3.7, "instruction": "three steps"}]
    report = relabel_join(store_dir, [_csv(tmp_path / "l.csv", rows)], Pipeline(labels=LabelsConfig(min_steps=4)))
    seg = Store.open(store_dir).segments().to_pylist()
    runs = [r for r in Store.open(store_dir).runs().to_pylist() if r["episode_id"] == "ep0001"]
    by_text = {(s["instruction"], s["run"]): s for s in seg}
    assert by_text[("clipped start", 0)]["first_step"] == 0
    assert by_text[("clipped end", runs[-1]["run"])]["last_step"] == runs[-1]["n_steps"] - 1
    assert [r.reason for r in report.rejects] == ["too_short"]
    strict = Pipeline(labels=LabelsConfig(min_steps=4, clip_tolerance_s=0.1))
    report = relabel_join(store_dir, [_csv(tmp_path / "l.csv", rows)], strict, replace=True)
    assert sorted(r.reason for r in report.rejects) == ["outside_episode", "outside_episode", "too_short"]


def test_overlaps_duplicates_and_many_files(store_dir, tmp_path):
    ep0 = {"episode_id": "ep0000", "start_s": 1.0, "end_s": 6.0}
    a = _csv(tmp_path / "a.csv", [
        {**ep0, "instruction": "push the red star up", "annotator": "ann"},
        {**ep0, "start_s": 2.0, "end_s": 4.0, "instruction": "push the red star", "annotator": "ann"},  # overlaps
        {**ep0, "instruction": "push the red star up!!", "annotator": "ann"},  # dup after cleaning
    ])
    b = write_labels(tmp_path / "b.jsonl", pa.Table.from_pylist([
        {**ep0, "instruction": "push the red star up", "annotator": "bob"},  # dup across files
    ]))
    b2 = write_labels(tmp_path / "b2.jsonl", pa.Table.from_pylist([
        {"episode_id": "ep0002", "start_frame": 30, "end_frame": 150, "instruction": "move the “blue cube” left",
         "annotator": "bob"},
    ]))
    c = write_labels(tmp_path / "c.parquet", pa.Table.from_pylist([
        {"episode_id": "ep0001", "start": 2.0, "end": 5.0, "instruction": "slide staryellow down", "label_id": "x1"}]))
    report = relabel_join(store_dir, [a, b, b2, c], Pipeline(labels=LabelsConfig(time_unit="s")))
    seg = Store.open(store_dir).segments()
    assert report.labels_read == 6 and not report.rejects
    assert seg.num_rows == report.accepted - report.merged_duplicates
    rows = {r["instruction"]: r for r in seg.to_pylist()}
    assert {r["count"] for r in seg.to_pylist() if r["instruction"] == "push the red star up"} == {3}
    assert report.merged_duplicates == 2 * sum(r["instruction"] == "push the red star up" for r in seg.to_pylist())
    up = rows["push the red star up"]
    assert up["source_file"] == str(a.resolve()) and up["source_row"] == 0
    assert rows["push the red star up"]["instruction_raw"] == "push the red star up"
    def span(text):
        parts = [r for r in seg.to_pylist() if r["instruction"] == text]
        return min(r["start_ns"] for r in parts), max(r["end_ns"] for r in parts)

    (i0, i1), (o0, o1) = span("push the red star"), span("push the red star up")
    assert o0 < i0 <= i1 < o1  # overlapping segments are both kept
    assert rows["move the blue cube left"]["source_file"].endswith("b2.jsonl")
    assert rows["slide staryellow down"]["label_id"] == "x1"
    assert len(set(seg.column("segment_id").to_pylist())) == seg.num_rows


def test_incremental_and_idempotent(store_dir, tmp_path):
    a = _csv(tmp_path / "a.csv", [{"episode_id": "ep0000", "start_s": 1.0, "end_s": 4.0, "instruction": "a"}])
    b = _csv(tmp_path / "b.csv", [{"episode_id": "ep0001", "start_s": 1.0, "end_s": 4.0, "instruction": "b"},
                                  {"episode_id": "zzz", "start_s": 1.0, "end_s": 4.0, "instruction": "bad"}])
    relabel_join(store_dir, [a], Pipeline(labels=LabelsConfig()))
    store = Store.open(store_dir)
    first = store.segments()
    again = relabel_join(store_dir, [a], Pipeline(labels=LabelsConfig()))
    assert again.files_skipped == 1 and again.labels_read == 0
    assert store.segments().equals(first)
    added = relabel_join(store_dir, [b], Pipeline(labels=LabelsConfig()))  # a new batch: only b is read
    assert added.labels_read == 2 and added.files_skipped == 0
    seg = store.segments()
    assert set(seg.column("instruction").to_pylist()) == {"a", "b"}
    assert [r.reason for r in store.rejects("relabel-join")] == ["unknown_episode"]
    assert relabel_join(store_dir, [a, b], Pipeline(labels=LabelsConfig())).labels_read == 0
    assert store.segments().equals(seg) and len(store.rejects("relabel-join")) == 1
    # an edited batch is redone
    _csv(a, [{"episode_id": "ep0000", "start_s": 1.0, "end_s": 4.0, "instruction": "a changed"}])
    relabel_join(store_dir, [a], Pipeline(labels=LabelsConfig()))
    assert set(store.segments().column("instruction").to_pylist()) == {"a changed", "b"}
    # new options: every recorded file again
    changed = relabel_join(store_dir, [], Pipeline(labels=LabelsConfig(lowercase=True)))
    assert changed.labels_read == 3
    meta = json.loads((store.root / META_FILE).read_text())
    assert meta["text_cleaning"]["lowercase"] is True and len(meta["files"]) == 2
    replaced = relabel_join(store_dir, [b], Pipeline(labels=LabelsConfig()), replace=True)
    assert set(Store.open(replaced.store).segments().column("instruction").to_pylist()) == {"b"}


def test_time_unit_is_never_guessed(store_dir, tmp_path):
    plain = _csv(tmp_path / "plain.csv", [{"episode_id": "ep0000", "start": 1.0, "end": 4.0, "instruction": "x"}])
    report = relabel_join(store_dir, [plain], Pipeline(labels=LabelsConfig()))
    assert [r.reason for r in report.rejects] == ["bad_time_unit"]
    bad_unit = _csv(tmp_path / "u.csv", [
        {"episode_id": "ep0000", "start": 1.0, "end": 4.0, "unit": "minutes", "instruction": "x"},
        {"episode_id": "ep0000", "start": 30, "end": 120, "unit": "frames", "instruction": "y"}])
    report = relabel_join(store_dir, [bad_unit], Pipeline(labels=LabelsConfig()), replace=True)
    assert [r.reason for r in report.rejects] == ["bad_time_unit"] and report.segments == 1
    with pytest.raises(LtdataError, match="strict"):
        relabel_join(store_dir, [bad_unit], Pipeline(labels=LabelsConfig()), replace=True, strict=True)


def test_gap_split_or_reject(gap_store, tmp_path):
    store = Store.open(gap_store)
    runs = store.runs().to_pylist()
    assert len(runs) == 2, runs
    cap = store.frames("gap", "main").column("capture_ns").to_numpy()
    f = int(np.argmax(np.diff(cap)))  # the last frame before the camera dropout
    labels = _csv(tmp_path / "g.csv", [
        {"episode_id": "gap", "start": 1.0, "end": 8.0, "unit": "s", "instruction": "across the gap"},
        {"episode_id": "gap", "start": f, "end": f + 1, "unit": "frame", "instruction": "inside the gap"},
        {"episode_id": "gap", "start": 1.0, "end": 3.0, "unit": "s", "instruction": "before"},
    ])
    work = tmp_path / "store"
    shutil.copytree(gap_store, work)
    report = relabel_join(work, [labels], Pipeline(labels=LabelsConfig()))
    seg = Store.open(work).segments().to_pylist()
    across = [s for s in seg if s["instruction"] == "across the gap"]
    assert sorted(s["run"] for s in across) == [0, 1] and report.split_labels == 1
    assert across[0]["last_step"] == runs[0]["n_steps"] - 1 or across[1]["last_step"] == runs[0]["n_steps"] - 1
    assert not report.rejects
    # two frames across the dropout: only run 0's last step (it shows frame f) lies between their captures
    edge = [s for s in seg if s["instruction"] == "inside the gap"]
    last = runs[0]["n_steps"] - 1
    assert [(s["run"], s["first_step"], s["last_step"]) for s in edge] == [(0, last, last)]
    report = relabel_join(work, [labels], Pipeline(labels=LabelsConfig(gap_policy="reject")))
    assert [(r.record, r.reason) for r in report.rejects] == [("row 0", "spans_gap")]
    assert sorted(s["instruction"] for s in Store.open(work).segments().to_pylist()) == ["before", "inside the gap"]


def test_synthetic_labels_demo_path(store_dir, raw_corpus, tmp_path):
    raw, _ = raw_corpus
    truths = {p.name: Truth.load(p / "truth.npz") for p in sorted(raw.iterdir()) if (p / "truth.npz").exists()}
    table = generate_labels(truths, seed=1)
    report = relabel_join(store_dir, [write_labels(tmp_path / "syn.csv", table)], Pipeline(labels=LabelsConfig()))
    assert {r.reason for r in report.rejects} >= {"unknown_episode", "bad_range", "empty_text", "outside_episode"}
    assert report.merged_duplicates >= 1
    assert report.segments >= 0.7 * table.num_rows - len(report.rejects)


def test_timeline_pieces_reproduce_frames():
    rng = np.random.default_rng(4)
    slots = np.flatnonzero(rng.random(3000) > 0.03)
    cap = 10**18 + np.rint(slots * 33_366_700.3 + 12.7).astype(np.int64)
    vid = np.rint(np.arange(slots.size) * 1e9 / 30).astype(np.int64)
    vid[1500:] += 1_000_000  # a VFR hiccup
    p = pieces(cap, vid)
    f = np.arange(slots.size)
    i = np.searchsorted(p["first_frame"], f, side="right") - 1
    k = f - p["first_frame"][i]
    assert np.max(np.abs(p["capture0_ns"][i] + np.rint(k * p["capture_step_ns"][i]) - cap)) <= 1000
    assert np.max(np.abs(p["video0_ns"][i] + np.rint(k * p["video_step_ns"][i]) - vid)) <= 1000
    assert p["first_frame"].size < slots.size / 10  # compact
    jitter = cap + rng.integers(-5000, 5000, cap.size)  # irregular clocks degrade to exact per-frame pieces
    q = pieces(jitter, vid)
    assert q["n_frames"].sum() == cap.size


def test_a_mistyped_label_path_is_reported_once_not_on_every_later_join(store_dir, tmp_path):
    good = _csv(tmp_path / "a.csv", [{"episode_id": "ep0000", "start_s": 1.0, "end_s": 4.0, "instruction": "a"}])
    typo = tmp_path / "a_typo.csv"
    first = relabel_join(store_dir, [good, typo], Pipeline(labels=LabelsConfig()))
    assert [(r.reason, r.file) for r in first.rejects] == [("missing_file", str(typo.resolve()))]
    later = _csv(tmp_path / "b.csv", [{"episode_id": "ep0001", "start_s": 1.0, "end_s": 4.0, "instruction": "b"}])
    second = relabel_join(store_dir, [later], Pipeline(labels=LabelsConfig()))
    assert second.rejects == [] and Store.open(store_dir).rejects("relabel-join") == []
    assert str(typo.resolve()) not in json.loads((Path(store_dir) / META_FILE).read_text())["files"]
    assert set(Store.open(store_dir).segments().column("instruction").to_pylist()) == {"a", "b"}
