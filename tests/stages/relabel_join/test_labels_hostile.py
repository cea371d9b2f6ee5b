"""relabel-join on hostile label files: each is a reject naming file, record and reason, the good files
are still joined, and nothing else changes (hashes before and after)."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pyarrow as pa
import pytest
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.config import LabelsConfig, Pipeline
from ltdata.errors import StrictError
from ltdata.labels.synthetic import write_labels
from ltdata.locks import LockedError, exclusive_lock
from ltdata.stages.relabel_join import relabel_join
from ltdata.store import Store, hash_file

# One good Label Studio task (frames 31..121 of ep0000), the shape of a real export.
GOOD_TASK = {
    "id": 1, "data": {"episode_id": "ep0000"},
    "annotations": [{"id": 11, "completed_by": {"id": 3, "email": "ann@example.com"}, "was_cancelled": False,
                     "result": [
        {"id": "r1", "type": "timelinelabels",
         "value": {"ranges": [{"start": 31, "end": 121}], "timelinelabels": ["behaviour"]}},
        {"id": "r1", "type": "textarea", "value": {"text": ["push the red star up"]}},
    ]}],
}


def _task(tid: int, text: str = "slide the blue cube left", **edit) -> dict:
    task = copy.deepcopy(GOOD_TASK)
    task["id"] = tid
    task["annotations"][0]["id"] = tid * 10
    task["annotations"][0]["result"][1]["value"]["text"] = [text]
    task.update(edit)
    return task


def _set(task: dict, path: tuple, value) -> dict:
    node = task
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return task


@pytest.fixture
def good_files(tmp_path) -> list[Path]:
    """A good native file and a good export: they must be joined whatever the bad file beside them holds."""
    csv = write_labels(tmp_path / "good.csv", pa.Table.from_pylist([
        {"episode_id": "ep0001", "start_s": 1.0, "end_s": 4.0, "instruction": "move the green star down"}]))
    export = tmp_path / "good_export.json"
    export.write_text(json.dumps([_task(7, "push the yellow heart right")]))
    return [csv, export]


def _hashes(paths: list[Path]) -> dict[str, str]:
    return {str(p): hash_file(p) for p in paths}


def _episode_hashes(store_dir: Path) -> dict[str, str]:
    return {str(p.relative_to(store_dir)): hash_file(p)
            for p in sorted((store_dir / "episodes").rglob("*")) if p.is_file()}


def _join_with_good(store_dir: Path, bad: Path, good: list[Path], **kw):
    before, episodes = _hashes([bad, *good]), _episode_hashes(store_dir)
    report = relabel_join(store_dir, [bad, *good], Pipeline(labels=LabelsConfig(**kw)), replace=True)
    assert _hashes([bad, *good]) == before and _episode_hashes(store_dir) == episodes
    instructions = set(Store.open(store_dir).segments().column("instruction").to_pylist())
    assert {"move the green star down", "push the yellow heart right"} <= instructions, "the good files must be joined"
    bad_rejects = [r for r in report.rejects if r.file == str(bad.resolve())]
    assert len(bad_rejects) == len(report.rejects), "only the bad file has rejects"
    return report, instructions


# ---------------------------------------------------------------------------- Label Studio shapes


SHAPES = {
    # name: (export, expected (record, reason, words in the message))
    "annotations_not_a_list": ([_task(1, annotations="oops"), _task(2)], ("task 1", "bad_label", "annotations")),
    "top_level_not_a_list": ({"tasks": [_task(1)]}, ("", "bad_label", "list of tasks")),
    "result_without_value": ([_set(_task(1), ("annotations", 0, "result", 0), {"id": "r1", "type": "timelinelabels"}),
                              _task(2)], ("task 1 annotation 10 result r1", "bad_label", "value: Field required")),
    "task_not_an_object": (["oops", 17, _task(2)], ("task #0", "bad_label", "valid dictionary")),
    "range_start_not_a_number": ([_set(_task(1), ("annotations", 0, "result", 0, "value", "ranges"),
                                       [{"start": "abc", "end": 40}]), _task(2)],
                                 ("task 1 annotation 10 region r1", "bad_range", "ranges[0].start")),
    "completed_by_a_list": ([_set(_task(1), ("annotations", 0, "completed_by"), [1, 2]), _task(2)],
                            ("task 1 annotation 10", "bad_label", "completed_by")),
    "text_a_number": ([_set(_task(1), ("annotations", 0, "result", 1, "value", "text"), 5), _task(2)],
                      ("task 1 annotation 10 result r1", "bad_label", "value.text")),
    "episode_id_a_dict": ([_set(_task(1), ("data", "episode_id"), {"a": 1}), _task(2)],
                          ("task 1", "bad_label", "data.episode_id")),
    "ranges_a_string": ([_set(_task(1), ("annotations", 0, "result", 0, "value", "ranges"), "0-10"), _task(2)],
                        ("task 1 annotation 10 region r1", "bad_label", "value.ranges")),
    "lone_surrogate_text": ([_set(_task(1), ("annotations", 0, "result", 1, "value", "text"), ["\ud800 up"]), _task(2)],
                            ("task 1 annotation 10 result r1", "bad_label", "Unicode")),
}


@pytest.mark.parametrize("name", sorted(SHAPES))
def test_malformed_label_studio_export_is_a_reject_good_files_joined(store_dir, good_files, tmp_path, name):
    export, (record, reason, words) = SHAPES[name]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(export))  # ASCII: a lone surrogate is written as the escape \\ud800
    report, instructions = _join_with_good(store_dir, bad, good_files)
    hit = [r for r in report.rejects if r.record == record and r.reason == reason]
    assert hit and words in hit[0].message, report.rejects
    assert str(bad.resolve()) == hit[0].file
    if isinstance(export, list) and len(export) > 1:  # the good task of the same file is joined too
        assert "slide the blue cube left" in instructions


def test_unparsable_and_absurdly_nested_json_are_file_rejects(store_dir, good_files, tmp_path):
    for name, text in (("broken.json", '[{"id": 1, '), ("deep.json", "[" * 200_000 + "]" * 200_000)):
        bad = tmp_path / name
        bad.write_text(text)
        report, _ = _join_with_good(store_dir, bad, good_files)
        assert [(r.record, r.reason) for r in report.rejects] == [("", "unreadable")]


# ---------------------------------------------------------------------------- native rows


@pytest.mark.parametrize("suffix", [".csv", ".jsonl", ".parquet"])
def test_one_non_numeric_cell_rejects_its_row_only(store_dir, good_files, tmp_path, suffix):
    rows = [{"episode_id": "ep0002", "start_s": 1.0, "end_s": 4.0, "instruction": "row zero"},
            {"episode_id": "ep0002", "start_s": "abc", "end_s": 4.0, "instruction": "row one"},
            {"episode_id": "ep0002", "start_s": 2.0, "end_s": 5.5, "instruction": "row two"}]
    bad = tmp_path / f"cells{suffix}"
    if suffix == ".jsonl":  # as people write it: numbers, and one string among them
        bad.write_text("".join(json.dumps(r) + "\n" for r in rows))
    else:  # CSV cells are text anyway; Parquet: a string column (what pandas writes for mixed values)
        write_labels(bad, pa.Table.from_pylist([{k: str(v) for k, v in r.items()} for r in rows]))
    report, instructions = _join_with_good(store_dir, bad, good_files)
    assert [(r.record, r.reason) for r in report.rejects] == [("row 1", "bad_range")]
    assert "start_s" in report.rejects[0].message and "abc" in report.rejects[0].message
    assert {"row zero", "row two"} <= instructions


def test_wrong_types_in_jsonl_rows_are_row_rejects(store_dir, good_files, tmp_path):
    bad = tmp_path / "types.jsonl"
    bad.write_text("\n".join([
        json.dumps({"episode_id": "ep0002", "start_s": 1.0, "end_s": 4.0, "instruction": "kept"}),
        json.dumps({"episode_id": 5, "start_s": 1.0, "end_s": 4.0, "instruction": "an int id"}),
        json.dumps({"episode_id": "ep0002", "start_s": True, "end_s": 4.0, "instruction": "a boolean time"}),
        json.dumps({"episode_id": "ep0002", "start_s": 1.0, "end_s": 4.0, "instruction": ["a", "list"]}),
        "{not json",
        json.dumps(["a", "list", "row"]),
    ]) + "\n")
    report, instructions = _join_with_good(store_dir, bad, good_files)
    got = [(r.record, r.reason, r.message.split(":")[0]) for r in report.rejects]
    assert got == [("row 1", "bad_label", "episode_id"), ("row 2", "bad_range", "start_s"),
                   ("row 3", "bad_label", "instruction"), ("row 4", "unreadable", "not a JSON object"),
                   ("row 5", "bad_label", "row is list, not an object")]
    assert "kept" in instructions


OVERFLOW_ROWS = [
    {"episode_id": "ep0002", "start": -1e10, "end": 2.0, "unit": "s"},  # -1e19 ns: overflowed int64 before
    {"episode_id": "ep0002", "start": -1e19, "end": 30, "unit": "frame"},
    {"episode_id": "ep0002", "start": 1.0, "end": 1e300, "unit": "s"},
    {"episode_id": "ep0002", "start": float("nan"), "end": 3.0, "unit": "s"},
    {"episode_id": "ep0002", "start": 1.0, "end": float("inf"), "unit": "s"},
    {"episode_id": "ep0002", "start": float("-inf"), "end": 40, "unit": "frame"},
    {"episode_id": "ep0002", "start": 1.0, "end": 4.0, "unit": "s"},  # good
]


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_overflowing_nan_and_inf_times_are_bad_range(store_dir, good_files, tmp_path, suffix):
    rows = [{**r, "instruction": f"label {i}"} for i, r in enumerate(OVERFLOW_ROWS)]
    bad = write_labels(tmp_path / f"times{suffix}", pa.Table.from_pylist(rows))
    report, instructions = _join_with_good(store_dir, bad, good_files)
    assert sorted((r.record, r.reason) for r in report.rejects) == [(f"row {i}", "bad_range") for i in range(6)]
    assert instructions >= {"label 6"} and not instructions & {f"label {i}" for i in range(6)}
    seg = Store.open(store_dir).segments().to_pylist()
    assert all(s["first_step"] >= 0 and s["start_ns"] > 0 for s in seg)


def test_strict_fails_on_overflow_and_leaves_the_store_untouched(store_dir, tmp_path):
    good = write_labels(tmp_path / "good.csv", pa.Table.from_pylist([
        {"episode_id": "ep0001", "start_s": 1.0, "end_s": 4.0, "instruction": "a first batch"}]))
    relabel_join(store_dir, [good], Pipeline(labels=LabelsConfig()))
    before = {p.name: hash_file(p) for p in store_dir.iterdir() if p.is_file()}
    bad = write_labels(tmp_path / "bad.csv", pa.Table.from_pylist([
        {"episode_id": "ep0002", "start_frame": -1e19, "end_frame": 30.0, "instruction": "from step zero?"}]))
    with pytest.raises(StrictError, match="bad_range"):
        relabel_join(store_dir, [bad], Pipeline(labels=LabelsConfig()), strict=True)
    result = CliRunner().invoke(app, ["relabel-join", str(store_dir), str(bad), "--strict"])
    assert result.exit_code == 1 and "bad_range" in result.output
    assert {p.name: hash_file(p) for p in store_dir.iterdir() if p.is_file()} == before


# ---------------------------------------------------------------------------- text


def test_null_text_is_empty_text_never_the_word_none(store_dir, good_files, tmp_path):
    export = [_set(_task(1), ("annotations", 0, "result", 1, "value", "text"), None),
              _set(_task(2), ("annotations", 0, "result", 1, "value", "text"), [None]),
              _set(_task(3), ("annotations", 0, "result", 1, "value"), {"text": []})]
    bad = tmp_path / "null.json"
    bad.write_text(json.dumps(export))
    report, instructions = _join_with_good(store_dir, bad, good_files)
    assert [(r.record, r.reason) for r in report.rejects] == [  # label_id: task/annotation/region
        (f"row {i} ({t}/{t * 10}/r1)", "empty_text") for i, t in enumerate((1, 2, 3))]
    native = tmp_path / "null.jsonl"
    native.write_text(json.dumps({"episode_id": "ep0002", "start_s": 1.0, "end_s": 4.0, "instruction": None}) + "\n")
    report, instructions = _join_with_good(store_dir, native, good_files)
    assert [r.reason for r in report.rejects] == ["empty_text"]
    assert not {"None", "none"} & instructions


def test_zero_width_and_bidi_characters_are_removed(store_dir, good_files, tmp_path):
    sneaky = "push\u200b the re\u200dd star \u202eleft\u202c\ufeff\u00ad now\u2066\u2069"
    labels = write_labels(tmp_path / "zw.jsonl", pa.Table.from_pylist([
        {"episode_id": "ep0002", "start_s": 1.0, "end_s": 4.0, "instruction": sneaky},
        {"episode_id": "ep0002", "start_s": 1.0, "end_s": 4.0, "instruction": "push the red star left now"}]))
    report = relabel_join(store_dir, [labels, *good_files], Pipeline(labels=LabelsConfig()))
    assert not report.rejects
    seg = [s for s in Store.open(store_dir).segments().to_pylist() if s["episode_id"] == "ep0002"]
    assert [(s["instruction"], s["count"]) for s in seg] == [("push the red star left now", 2)]  # one, not two
    assert seg[0]["instruction_raw"] == sneaky  # the raw text is kept as it was


def test_long_instruction_is_a_row_reject(store_dir, good_files, tmp_path):
    rows = [{"episode_id": "ep0002", "start_s": 1.0, "end_s": 4.0, "instruction": "push " * 7200},  # 36 kB
            {"episode_id": "ep0002", "start_s": 1.0, "end_s": 4.0, "instruction": "é" * 256},  # 512 bytes: fits
            {"episode_id": "ep0002", "start_s": 1.0, "end_s": 4.0, "instruction": "é" * 256 + "x"}]  # 513 bytes
    bad = write_labels(tmp_path / "long.csv", pa.Table.from_pylist(rows))
    report, instructions = _join_with_good(store_dir, bad, good_files)
    assert [(r.record, r.reason) for r in report.rejects] == [("row 0", "text_too_long"), ("row 2", "text_too_long")]
    assert "35999 UTF-8 bytes" in report.rejects[0].message  # "push " x 7200, trailing space trimmed
    assert "é" * 256 in instructions
    small = relabel_join(store_dir, [bad], Pipeline(labels=LabelsConfig(max_instruction_bytes=20)), replace=True)
    assert [r.reason for r in small.rejects] == ["text_too_long"] * 3


def test_unsafe_episode_id_is_invalid_id(store_dir, good_files, tmp_path):
    rows = [{"episode_id": e, "start_s": 1.0, "end_s": 4.0, "instruction": "x"}
            for e in ("../../etc", "/abs/ep", ".", "ep 1", "e" * 300)]
    rows.append({"episode_id": "ep9999", "start_s": 1.0, "end_s": 4.0, "instruction": "x"})
    bad = write_labels(tmp_path / "ids.csv", pa.Table.from_pylist(rows))
    report, _ = _join_with_good(store_dir, bad, good_files)
    assert [r.reason for r in report.rejects] == ["invalid_id"] * 5 + ["unknown_episode"]
    assert "300 characters" in report.rejects[4].message


# ---------------------------------------------------------------------------- the store lock


def test_a_second_writer_is_refused_while_the_store_is_locked(store_dir, good_files):
    before = {p.name: hash_file(p) for p in store_dir.iterdir() if p.is_file()}
    with exclusive_lock(store_dir, "store"):
        with pytest.raises(LockedError, match="in use by pid"):
            relabel_join(store_dir, good_files, Pipeline(labels=LabelsConfig()))
        result = CliRunner().invoke(app, ["relabel-join", str(store_dir), *map(str, good_files)])
        assert result.exit_code == 1
        assert "in use by pid" in result.output and "Traceback" not in result.output
    assert {p.name: hash_file(p) for p in store_dir.iterdir() if p.is_file() and p.name != ".lock"} == before
    relabel_join(store_dir, good_files, Pipeline(labels=LabelsConfig()))  # released: joins now
    assert not (store_dir / ".lock").exists()
    assert set(Store.open(store_dir).segments().column("instruction").to_pylist()) == {
        "move the green star down", "push the yellow heart right"}
