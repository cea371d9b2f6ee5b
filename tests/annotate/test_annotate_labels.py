"""The annotators' label log: native file relabel-join reads, ownership, crash safety, several writers at once."""

from __future__ import annotations

import multiprocessing as mp
import os
from pathlib import Path

import pytest

from ltdata.annotate.app import horizon
from ltdata.annotate.labellog import LabelLog, LabelRefused
from ltdata.config import AnnotateConfig
from ltdata.labels.readers import read_label_file

TRICKY = ['push the "red" star, left', "multi\nline, text", "don't → stop ★", "  spaces  "]


def test_labels_round_trip_through_the_native_reader(tmp_path):
    log = LabelLog(tmp_path)
    made = [log.put("ep0", "alice", 10 * i, 10 * i + 25, text, 0.8) for i, text in enumerate(TRICKY)]
    edited = log.put("ep0", "alice", 3, 40, "edited text", 1.2, label_id=made[1].label_id)
    log.delete("ep0", "alice", made[2].label_id)
    want = {(m.label_id, m.start_frame, m.end_frame, m.instruction) for m in (made[0], made[3])}
    want.add((edited.label_id, 3, 40, "edited text"))
    got = read_label_file(log.labels_path("ep0"))
    assert not got.rejects
    rows = got.labels.to_pylist()
    assert {(r["label_id"], int(r["start"]), int(r["end"]), r["instruction_raw"]) for r in rows} == want
    assert {r["unit"] for r in rows} == {"frame"} and {r["annotator"] for r in rows} == {"alice"}
    assert {(lb.label_id, lb.start_frame, lb.end_frame, lb.instruction) for lb in log.labels("ep0")} == want


def test_only_the_owner_changes_a_label(tmp_path):
    log = LabelLog(tmp_path)
    lb = log.put("ep0", "alice", 0, 10, "a", 0.3)
    with pytest.raises(LabelRefused, match="belongs to 'alice'"):
        log.put("ep0", "bob", 0, 20, "b", 0.6, label_id=lb.label_id)
    with pytest.raises(LabelRefused, match="belongs to 'alice'"):
        log.delete("ep0", "bob", lb.label_id)
    with pytest.raises(LabelRefused, match="no label"):
        log.delete("ep0", "alice", "alice-unknown")
    with pytest.raises(LabelRefused, match="start frame < end frame"):
        log.put("ep0", "alice", 10, 10, "x", 0.0)
    assert [x.instruction for x in log.labels("ep0")] == ["a"]


def test_a_torn_line_is_ignored_and_nothing_else_is_lost(tmp_path):
    log = LabelLog(tmp_path)
    first = log.put("ep0", "alice", 0, 10, "kept", 0.3)
    with open(log.log_path("ep0"), "ab") as fh:  # a crash in the middle of an append
        fh.write(b'{"op": "put", "label_id": "alice-torn", "annot')
    assert [x.label_id for x in log.labels("ep0")] == [first.label_id]
    second = log.put("ep0", "alice", 5, 30, "after the crash", 0.8)
    assert [x.label_id for x in log.labels("ep0")] == [first.label_id, second.label_id]
    lines = log.log_path("ep0").read_bytes().split(b"\n")
    assert b"alice-torn" in lines[1] and b"after the crash" in lines[2]  # the torn line stays, closed


def test_compaction_restores_a_label_file_lost_in_a_crash(tmp_path):
    log = LabelLog(tmp_path)
    log.put("ep0", "alice", 0, 10, "one", 0.3)
    log.put("ep1", "bob", 0, 10, "two", 0.3)
    good = log.labels_path("ep0").read_bytes()
    log.labels_path("ep0").write_bytes(b"")  # renamed before its data reached the disk
    log.labels_path("ep1").unlink()
    assert LabelLog(tmp_path).compact_all() == 2
    assert log.labels_path("ep0").read_bytes() == good
    assert read_label_file(log.labels_path("ep1")).labels.column("instruction_raw").to_pylist() == ["two"]
    assert LabelLog(tmp_path).compact_all() == 0  # idempotent


def _writer(root: str, who: str, n: int) -> None:
    log = LabelLog(root)
    for i in range(n):
        lb = log.put("ep0", who, i, i + 30, f"{who} label {i}", 1.0)
        if i % 3 == 0:  # edits and deletes interleave with the other writers' appends
            log.put("ep0", who, i, i + 31, f"{who} label {i} edited", 1.0, label_id=lb.label_id)
        if i % 5 == 4:
            log.delete("ep0", who, lb.label_id)


def test_several_annotators_at_once_lose_no_edit(tmp_path):
    n = 20
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_writer, args=(str(tmp_path), who, n)) for who in ("alice", "bob", "carol")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(100)
        assert p.exitcode == 0
    want = {f"{who} label {i}" + (" edited" if i % 3 == 0 else "") for who in ("alice", "bob", "carol")
            for i in range(n) if i % 5 != 4}
    log = LabelLog(tmp_path)
    assert {lb.instruction for lb in log.labels("ep0")} == want
    rows = read_label_file(log.labels_path("ep0")).labels
    assert set(rows.column("instruction_raw").to_pylist()) == want
    n_ops = 3 * (n + len(range(0, n, 3)) + len(range(4, n, 5)))
    assert log.log_path("ep0").read_bytes().count(b"\n") == n_ops  # one line per change, none lost or torn
    assert not [p for p in os.listdir(log.root) if ".tmp-" in p]


def test_horizon_follows_the_pipeline_thresholds():
    cfg = AnnotateConfig(short_max_s=4.0, medium_max_s=30.0)
    assert [horizon(d, cfg) for d in (0.5, 4.0, 4.01, 30.0, 31.0)] == ["short", "short", "medium", "medium", "long"]


def test_episode_ids_must_be_safe(tmp_path):
    from ltdata.errors import LtdataError

    with pytest.raises(LtdataError, match="episode id"):
        LabelLog(tmp_path).put("../evil", "alice", 0, 10, "x", 0.3)
    assert not (Path(tmp_path).parent / "evil.log.jsonl").exists()
