"""Ingest against hostile or careless raw input: ids and camera names that would become paths,
malformed manifests, paths out of the episode folder, devices, garbage files, implausible values.

Every case runs against a store that already holds two episodes and checks that their files and
rows are untouched (hashes before and after), besides the reject reason.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ltdata.config import apply_overrides
from ltdata.errors import LtdataError
from ltdata.stages.ingest import ingest
from ltdata.store import Store
from tests.support.pipelines import small_pipeline

from .ingest_hostile_support import assert_kept, kept_digest, tree_digest


def set_manifest(ep, **changes):
    m = json.loads((ep / "manifest.json").read_text())
    for key, value in changes.items():
        node = m
        *parents, leaf = key.split(".")
        for part in parents:
            node = node[int(part)] if part.isdigit() else node[part]
        node[leaf] = value
    (ep / "manifest.json").write_text(json.dumps(m))


def run(raw, store, **overrides):
    report = ingest(raw, store, small_pipeline(**overrides), qa_plots=False)
    return report, [r for r in report.rejects if r.reason != "not_an_episode"]


# ---------------------------------------------------------------------------- ids and names


@pytest.mark.parametrize("bad_id", ["", ".", "..", "ABSOLUTE", "../../victim", "a/b", "x" * 300, None, {"a": 1}, "-rf"])
def test_hostile_episode_ids_are_rejected_and_delete_nothing(bad_id, make_episode, store, tmp_path):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "precious.txt").write_text("keep me")
    if bad_id == "ABSOLUTE":
        bad_id = str(victim)
    ep, _ = make_episode("bad", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    set_manifest(ep, episode_id=bad_id)
    (ep / "main.mp4").unlink()  # rejected later too: the old code then deleted store/episodes/<id>
    before, outside = kept_digest(store), tree_digest(tmp_path / "victim")
    report, rejects = run(tmp_path / "raw_b", store)
    assert report.episodes == 0 and [r.reason for r in rejects] == ["invalid_id"], [str(r) for r in rejects]
    assert rejects[0].record == "episode_id" and rejects[0].file.endswith("bad/manifest.json")
    assert_kept(store, before)
    assert tree_digest(tmp_path / "victim") == outside
    assert (store / "store.json").exists()


@pytest.mark.parametrize("eid", ["", ".", "..", "../x", "/tmp", "link"])
def test_the_store_refuses_paths_outside_it(eid, store, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "f").write_text("keep")
    (store / "episodes" / "link").symlink_to(outside)  # a symlink planted in the store
    before = kept_digest(store)
    with pytest.raises(LtdataError, match="refusing to write or delete outside"):
        Store(store).discard_episode(eid)
    with pytest.raises(LtdataError, match="refusing to write or delete outside"):
        Store(store).frames_path("keep1", "/../../../x")
    assert (outside / "f").read_text() == "keep"
    assert_kept(store, before)


def test_non_utf8_folder_name_is_rejected_and_the_batch_goes_on(make_episode, store, tmp_path):
    good, _ = make_episode("good", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    odd = tmp_path / "raw_b" / os.fsdecode(b"ep\xff\xfe")
    shutil.copytree(good, odd)
    set_manifest(odd, episode_id="odd")
    before = kept_digest(store)
    report, rejects = run(tmp_path / "raw_b", store)
    assert report.episodes == 1
    assert [(r.reason, r.file) for r in rejects] == [("invalid_id", str(tmp_path / "raw_b") + "/ep\\xff\\xfe")]
    json.dumps(rejects[0].message).encode("utf-8")  # the report prints and encodes anywhere
    (store / "rejects.jsonl").read_text(encoding="utf-8")
    assert_kept(store, before)
    assert "good" in Store.open(store).episode_ids()


def test_non_utf8_manifest_path_is_a_bad_manifest(make_episode, store, tmp_path):
    ep, _ = make_episode("bad", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    (ep / "manifest.json").write_text((ep / "manifest.json").read_text().replace('"main.mp4"', '"main\\udcff.mp4"'))
    before = kept_digest(store)
    _, rejects = run(tmp_path / "raw_b", store)
    assert [(r.reason, r.record) for r in rejects] == [("bad_manifest", "cameras[0].path")]
    assert_kept(store, before)


@pytest.mark.parametrize("name", ["/../../x/pwned", "../pwned", "a/b", ".", "..", "", "main\x00"])
def test_camera_names_cannot_leave_the_store(name, make_episode, store, tmp_path):
    ep, _ = make_episode("bad", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    set_manifest(ep, **{"cameras.0.name": name})
    before, everything = kept_digest(store), set(tree_digest(tmp_path))
    _, rejects = run(tmp_path / "raw_b", store)
    assert [(r.reason, r.record) for r in rejects] == [("invalid_id", "cameras[0].name")], [str(r) for r in rejects]
    assert_kept(store, before)
    new = set(tree_digest(tmp_path)) - everything
    assert not [p for p in new if "pwned" in p or "frames." in p], new


def test_duplicate_camera_names_are_rejected_not_merged(make_episode, store, tmp_path):
    ep, _ = make_episode("bad", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    m = json.loads((ep / "manifest.json").read_text())
    m["cameras"].append({**m["cameras"][0], "primary": False})
    (ep / "manifest.json").write_text(json.dumps(m))
    before = kept_digest(store)
    _, rejects = run(tmp_path / "raw_b", store)
    assert [r.reason for r in rejects] == ["bad_manifest"]
    assert "cameras[1].name 'main' repeats cameras[0].name" in rejects[0].message
    assert_kept(store, before)


# ---------------------------------------------------------------------------- duplicate episode ids


def test_duplicate_episode_ids_keep_the_first_folder_with_any_worker_count(make_episode, tmp_path):
    from ltdata.executor import LocalExecutor

    raw = tmp_path / "raw"
    a, _ = make_episode("a", raw_dir=raw, duration_s=3.0, seed=1)
    z, _ = make_episode("z", raw_dir=raw, duration_s=3.0, seed=2)  # other content, same id below
    make_episode("b", raw_dir=raw, duration_s=3.0, seed=3)
    set_manifest(z, episode_id="a")
    digests = []
    for workers in (1, 2):
        out = tmp_path / f"store{workers}"
        report = ingest(raw, out, small_pipeline(), executor=LocalExecutor(workers), qa_plots=False)
        assert report.episodes == 2
        dup = [r for r in report.rejects if r.reason == "duplicate_episode"]
        assert len(dup) == 1 and dup[0].file == str(z / "manifest.json") and str(a) in dup[0].message
        store = Store.open(out)
        raw_dirs = dict(zip(store.episode_ids(), store.episodes()["raw_dir"].to_pylist()))
        assert raw_dirs == {"a": str(a), "b": str(raw / "b")}
        digests.append(tree_digest(out / "episodes"))
    assert digests[0] == digests[1]
    first_only = tmp_path / "first_only"
    shutil.copytree(a, first_only / "a")
    ingest(first_only, tmp_path / "ref", small_pipeline(), qa_plots=False)
    ref = Store.open(tmp_path / "ref").steps("a")
    assert Store.open(tmp_path / "store2").steps("a").column("action").to_pylist() == ref.column("action").to_pylist()


# ---------------------------------------------------------------------------- manifest schema


WRONG_TYPES = {
    "version_word": ({"version": "one"}, "version"),
    "version_newer": ({"version": 2}, "version"),
    "robot_log_string": ({"robot_log": "robot.parquet"}, "robot_log"),
    "robot_log_path_number": ({"robot_log.path": 3}, "robot_log.path"),
    "robot_log_format_unknown": ({"robot_log.format": "xls"}, "robot_log.format"),
    "robot_log_topic_list": ({"robot_log.topic": ["/a"]}, "robot_log.topic"),
    "cameras_string": ({"cameras": "main"}, "cameras"),
    "cameras_empty": ({"cameras": []}, "cameras"),
    "camera_path_number": ({"cameras.0.path": 5}, "cameras[0].path"),
    "camera_primary_string": ({"cameras.0.primary": "yes"}, "cameras[0].primary"),
    "camera_start_time_string": ({"cameras.0.start_time": "0"}, "cameras[0].start_time"),
    "camera_latency_negative": ({"cameras.0.latency_ms": -5}, "cameras[0].latency_ms"),
    "camera_latency_string": ({"cameras.0.latency_ms": "80"}, "cameras[0].latency_ms"),
    "camera_unknown_key": ({"cameras.0.latency": 0.08}, "cameras[0].latency"),
    "prompts_string": ({"prompts": "pick"}, "prompts"),
    "prompts_numbers": ({"prompts": [1, 2]}, "prompts[0]"),
    "extra_list": ({"extra": [1]}, "extra"),
    "time_unit_word": ({"time_unit": "hours"}, "time_unit"),
    "operator_number": ({"operator": 5}, "operator"),
    "unknown_key": ({"camras": []}, "camras"),
}


@pytest.mark.parametrize("case", sorted(WRONG_TYPES))
def test_malformed_manifest_fields_are_rejects_naming_the_field(case, make_episode, store, tmp_path):
    changes, field = WRONG_TYPES[case]
    ep, _ = make_episode("bad", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    set_manifest(ep, **changes)
    before = kept_digest(store)
    report, rejects = run(tmp_path / "raw_b", store)
    assert report.episodes == 0
    assert [(r.reason, r.record) for r in rejects] == [("bad_manifest", field)], [str(r) for r in rejects]
    assert rejects[0].message.startswith(f"{field}: ")
    assert_kept(store, before)


@pytest.mark.parametrize("text,needle", [
    ("{not json", "not valid JSON"),
    ('{"format": "ltdata-raw", "version": NaN}', "NaN is not JSON"),
    ('{"format": "ltdata-raw", "episode_id": "a", "episode_id": "b"}', "appears twice"),
    ("[" * 50000, "not valid JSON"),
    ("[]", "must be a JSON object"),
])
def test_malformed_manifest_json_is_a_reject(text, needle, make_episode, store, tmp_path):
    good, _ = make_episode("good", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    bad, _ = make_episode("bad", raw_dir=tmp_path / "raw_b", duration_s=3.0, seed=4)
    (bad / "manifest.json").write_text(text)
    before = kept_digest(store)
    report, rejects = run(tmp_path / "raw_b", store)
    assert report.episodes == 1
    assert [r.reason for r in rejects] == ["bad_manifest"] and needle in rejects[0].message
    assert_kept(store, before)


def test_manifest_latency_ms_is_read(make_episode, tmp_path):
    from ltdata.sources.raw import read_manifest

    ep, _ = make_episode("ep", duration_s=3.0)
    set_manifest(ep, **{"cameras.0.latency_ms": 95.5})
    assert read_manifest(ep).cameras[0].latency_ms == 95.5


# ---------------------------------------------------------------------------- paths and files


def _outside_cases(ep, tmp_path):
    secret = tmp_path / "secret"
    secret.mkdir()
    shutil.copy(ep / "robot.parquet", secret / "robot.parquet")
    (ep / "link.parquet").symlink_to(secret / "robot.parquet")
    return {"absolute": str(secret / "robot.parquet"), "dotdot": "../../secret/robot.parquet",
            "symlink": "link.parquet"}


@pytest.mark.parametrize("how", ["absolute", "dotdot", "symlink"])
def test_manifest_paths_stay_in_the_episode_folder(how, make_episode, store, tmp_path):
    ep, _ = make_episode("bad", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    set_manifest(ep, **{"robot_log.path": _outside_cases(ep, tmp_path)[how]})
    before = kept_digest(store)
    _, rejects = run(tmp_path / "raw_b", store)
    assert [(r.reason, r.record) for r in rejects] == [("path_outside", "robot_log.path")], [str(r) for r in rejects]
    assert_kept(store, before)
    report, rejects = run(tmp_path / "raw_b", store, **{"inputs.allow_outside_paths": True})
    assert report.episodes == 1 and not rejects  # the pipeline option allows them


def test_symlinked_episode_folders_are_followed_once(make_episode, tmp_path):
    elsewhere, _ = make_episode("linked", raw_dir=tmp_path / "elsewhere", duration_s=3.0)
    raw = tmp_path / "raw"
    make_episode("plain", raw_dir=raw, duration_s=3.0)
    (raw / "a_link").symlink_to(elsewhere)
    (raw / "b_same").symlink_to(elsewhere)  # a second way to the same folder
    (raw / "group").mkdir()
    (raw / "group" / "loop").symlink_to(raw)  # a cycle
    report, rejects = run(raw, tmp_path / "store")
    assert sorted(Store.open(tmp_path / "store").episode_ids()) == ["linked", "plain"]
    assert not rejects and report.episodes == 2


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom", "fifo", "dir"])
def test_only_regular_files_are_opened(device, make_episode, store, tmp_path):
    ep, _ = make_episode("bad", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    if device == "fifo":
        os.mkfifo(ep / "robot.fifo")
        path = "robot.fifo"
    elif device == "dir":
        (ep / "robot_dir.parquet").mkdir()
        path = "robot_dir.parquet"
    else:
        path = device
    set_manifest(ep, **{"robot_log.path": path, "robot_log.format": "parquet"})
    before = kept_digest(store)
    _, rejects = run(tmp_path / "raw_b", store, **{"inputs.allow_outside_paths": True})
    assert [(r.reason, r.record) for r in rejects] == [("not_a_file", "robot_log.path")], [str(r) for r in rejects]
    assert_kept(store, before)


def test_inputs_over_the_size_limit_are_rejected_before_reading(make_episode, store, tmp_path):
    ep, _ = make_episode("bad", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    before = kept_digest(store)
    _, rejects = run(tmp_path / "raw_b", store, **{"inputs.max_table_mb": 0.001})
    assert [(r.reason, r.record) for r in rejects] == [("too_large", "robot_log.path")]
    assert_kept(store, before)


@pytest.mark.parametrize("blob", ["random", "truncated", "empty"])
def test_garbage_mcap_is_a_reject(blob, make_episode, store, tmp_path):
    from mcap.writer import Writer

    ep, _ = make_episode("bad", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    with open(ep / "robot.mcap", "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name="state", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/state", message_encoding="json", schema_id=sid)
        for row in pq.read_table(ep / "robot.parquet").to_pylist():
            w.add_message(cid, log_time=row["time"], data=json.dumps(row).encode(), publish_time=row["time"])
        w.finish()
    data = (ep / "robot.mcap").read_bytes()
    blobs = {"random": np.random.default_rng(0).bytes(5000), "truncated": data[: len(data) // 2], "empty": b""}
    (ep / "robot.mcap").write_bytes(blobs[blob])
    set_manifest(ep, **{"robot_log.path": "robot.mcap", "robot_log.format": "mcap"})
    before = kept_digest(store)
    report, rejects = run(tmp_path / "raw_b", store)
    assert report.episodes == 0 and [r.reason for r in rejects] == ["unreadable"], [str(r) for r in rejects]
    assert rejects[0].file.endswith("robot.mcap")
    assert_kept(store, before)


# ---------------------------------------------------------------------------- values


def _rewrite_log(ep, fn):
    table = pq.read_table(ep / "robot.parquet")
    pq.write_table(fn(table), ep / "robot.parquet")


def _scaled(table, name, fn):
    return table.set_column(table.column_names.index(name), name, pa.array(fn(table[name].to_numpy().copy())))


def _one(value):
    def put(v):
        v[40] = value
        return v
    return put


VALUES = {
    "huge_target": (lambda t: _scaled(t, "target_x", _one(1e39)), "out_of_bounds"),
    "millimetres": (lambda t: _scaled(_scaled(t, "effector_x", lambda v: v * 1000), "target_x", lambda v: v * 1000),
                    "out_of_bounds"),
    "far_effector": (lambda t: _scaled(t, "effector_y", _one(-3.0)), "out_of_bounds"),
}


@pytest.mark.parametrize("case", sorted(VALUES))
def test_implausible_positions_are_rejected(case, make_episode, store, tmp_path):
    fn, reason = VALUES[case]
    ep, _ = make_episode("bad", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    _rewrite_log(ep, fn)
    before = kept_digest(store)
    report, rejects = run(tmp_path / "raw_b", store)
    assert report.episodes == 0 and [r.reason for r in rejects] == [reason], [str(r) for r in rejects]
    assert rejects[0].file.endswith("robot.parquet") and rejects[0].record.startswith("t=")
    assert_kept(store, before)


def test_bounds_follow_the_pipeline(make_episode, tmp_path):
    ep, _ = make_episode("mm", duration_s=3.0)
    _rewrite_log(ep, lambda t: _scaled(_scaled(t, "effector_x", lambda v: v * 1000), "target_x", lambda v: v * 1000))
    report, rejects = run(ep.parent, tmp_path / "store", **{"inputs.position_box_m": [100.0, 700.0, -0.4, 0.4]})
    assert report.episodes == 1 and not [r for r in rejects if r.reason == "out_of_bounds"]
    with pytest.raises(LtdataError, match="position_box_m"):
        run(ep.parent, tmp_path / "store2", **{"inputs.position_box_m": [1.0, 0.0, 0.0, 1.0]})


def test_inf_rows_are_dropped_and_all_nan_extra_columns_are_not_carried(make_episode, store, tmp_path):
    ep, _ = make_episode("vals", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    _rewrite_log(ep, lambda t: _scaled(_scaled(t, "target_x", _one(np.inf)), "joint_1", lambda v: v * np.nan))
    before = kept_digest(store)
    report, rejects = run(tmp_path / "raw_b", store)
    assert report.episodes == 1
    assert {(r.reason, r.record) for r in rejects} == {("non_finite", "row 40"), ("non_finite", "column joint_1")}
    steps = Store.open(store).steps("vals")
    assert "extra.joint_1" not in steps.column_names
    for col in ("effector_translation", "effector_target_translation", "action"):
        assert np.isfinite(np.asarray(steps.column(col).to_pylist())).all()
    assert_kept(store, before)


def test_all_nan_required_column_rejects_the_episode(make_episode, store, tmp_path):
    ep, _ = make_episode("bad", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    _rewrite_log(ep, lambda t: _scaled(t, "effector_y", lambda v: v * np.nan))
    before = kept_digest(store)
    report, rejects = run(tmp_path / "raw_b", store)
    assert report.episodes == 0 and "too_short" in {r.reason for r in rejects}
    assert_kept(store, before)


@pytest.mark.parametrize("key,value", [("episode_timeout_s", -1.0), ("max_table_mb", float("nan")),
                                       ("position_box_m", [0.0, 1.0, 0.0])])
def test_the_inputs_section_is_checked_when_loaded(key, value):
    with pytest.raises(LtdataError, match=f"inputs.{key}"):
        apply_overrides(small_pipeline(), {f"inputs.{key}": value})
