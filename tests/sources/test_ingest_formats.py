"""Raw robot-log formats, column mapping, time units, PTS timing and hardware clocks."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.csv as pcsv
import pyarrow.parquet as pq
import pytest

from ltdata.config import apply_overrides
from ltdata.stages.ingest import ingest
from ltdata.store import Store
from tests.support.pipelines import small_pipeline


def _manifest(ep, **robot_log):
    m = json.loads((ep / "manifest.json").read_text())
    m["robot_log"].update(robot_log)
    return m


def _write_manifest(ep, m):
    (ep / "manifest.json").write_text(json.dumps(m))


def _reference_steps(make_episode, tmp_path):
    ep, truth = make_episode("ep", seed=5)
    ingest(ep.parent, tmp_path / "ref", small_pipeline(), qa_plots=False)
    return ep, Store.open(tmp_path / "ref").steps("ep")


def _steps_equal(a, b):
    for col in ("time_ns", "effector_translation", "effector_target_translation", "action", "main.frame_index"):
        assert a.column(col).to_pylist() == b.column(col).to_pylist(), col


@pytest.mark.parametrize("fmt", ["csv", "jsonl"])
def test_tabular_formats_give_identical_steps(fmt, make_episode, tmp_path):
    ep, ref = _reference_steps(make_episode, tmp_path)
    table = pq.read_table(ep / "robot.parquet")
    if fmt == "csv":
        pcsv.write_csv(table, ep / "robot.csv")
    else:
        with open(ep / "robot.jsonl", "w") as fh:
            for row in table.to_pylist():
                fh.write(json.dumps(row) + "\n")
    (ep / "robot.parquet").unlink()
    _write_manifest(ep, _manifest(ep, path=f"robot.{fmt}", format=fmt))
    ingest(ep.parent, tmp_path / fmt, small_pipeline(), qa_plots=False)
    _steps_equal(Store.open(tmp_path / fmt).steps("ep"), ref)


def test_mcap_json_with_nested_fields_and_mapping(make_episode, tmp_path):
    from mcap.writer import Writer

    ep, ref = _reference_steps(make_episode, tmp_path)
    table = pq.read_table(ep / "robot.parquet").to_pylist()
    with open(ep / "robot.mcap", "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name="state", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/robot/state", message_encoding="json", schema_id=sid)
        other = w.register_channel(topic="/other", message_encoding="json", schema_id=sid)
        for row in table:
            msg = {"effector": {"x": row["effector_x"], "y": row["effector_y"]},
                   "cmd": {"x": row["target_x"], "y": row["target_y"]}, "joint_1": row["joint_1"]}
            w.add_message(cid, log_time=row["time"], data=json.dumps(msg).encode(), publish_time=row["time"])
            w.add_message(other, log_time=row["time"], data=b"{}", publish_time=row["time"])
        w.finish()
    (ep / "robot.parquet").unlink()
    _write_manifest(ep, _manifest(ep, path="robot.mcap", format="mcap"))
    mapping = {"effector_x": "effector.x", "effector_y": "effector.y", "target_x": "cmd.x", "target_y": "cmd.y"}
    pipe = apply_overrides(small_pipeline(), {"robot_log.columns": mapping})
    # two topics and none named: a clear reject
    report = ingest(ep.parent, tmp_path / "mcap0", pipe, qa_plots=False)
    assert report.episodes == 0 and "robot_log.mcap_topic" in report.rejects[0].message
    pipe = apply_overrides(pipe, {"robot_log.mcap_topic": "/robot/state"})
    ingest(ep.parent, tmp_path / "mcap", pipe, qa_plots=False)
    steps = Store.open(tmp_path / "mcap").steps("ep")
    _steps_equal(steps, ref)
    assert "extra.joint_1" in steps.column_names


def test_mcap_ros2_messages(make_episode, tmp_path):
    from mcap_ros2.writer import Writer

    ep, ref = _reference_steps(make_episode, tmp_path)
    table = pq.read_table(ep / "robot.parquet").to_pylist()
    with open(ep / "robot.mcap", "wb") as fh:
        w = Writer(fh)
        schema = w.register_msgdef(
            "ltdata_msgs/RobotState",
            "float64 effector_x\nfloat64 effector_y\nfloat64 target_x\nfloat64 target_y\nfloat64 joint_1\n",
        )
        for row in table:
            msg = {k: row[k] for k in ("effector_x", "effector_y", "target_x", "target_y", "joint_1")}
            w.write_message("/state", schema, msg, log_time=row["time"], publish_time=row["time"])
        w.finish()
    (ep / "robot.parquet").unlink()
    _write_manifest(ep, _manifest(ep, path="robot.mcap", format="mcap"))
    ingest(ep.parent, tmp_path / "ros2", small_pipeline(), qa_plots=False)
    _steps_equal(Store.open(tmp_path / "ros2").steps("ep"), ref)


@pytest.mark.parametrize("unit,scale", [("s", 1e-9), ("ms", 1e-6), ("us", 1e-3)])
def test_time_unit_auto_picks_the_unit(unit, scale, make_episode, tmp_path):
    ep, ref = _reference_steps(make_episode, tmp_path)
    t = pq.read_table(ep / "robot.parquet")
    pq.write_table(t.set_column(0, "time", pa.array(t["time"].to_numpy() * scale)), ep / "robot.parquet")
    f = pq.read_table(ep / "main.frames.parquet")
    pq.write_table(pa.table({"receive_time": pa.array(f["receive_time"].to_numpy() * scale)}),
                   ep / "main.frames.parquet")
    m = _manifest(ep)
    m["time_unit"] = "auto"
    _write_manifest(ep, m)
    ingest(ep.parent, tmp_path / unit, small_pipeline(), qa_plots=False)
    store = Store.open(tmp_path / unit)
    meta = store.episode_meta("ep")
    assert meta["robot_log"]["time_unit"] == unit and meta["cameras"]["main"]["time_unit"] == unit
    steps = store.steps("ep")
    # float seconds lose sub-microsecond precision, which may move the grid anchor by at most a tick boundary
    assert abs(steps.num_rows - ref.num_rows) <= 1


def test_pts_timing_without_sidecar(make_episode, tmp_path):
    ep, truth = make_episode("pts", drop_rate=0.0, jitter_s=0.0)
    receive = pq.read_table(ep / "main.frames.parquet")["receive_time"].to_numpy()
    (ep / "main.frames.parquet").unlink()
    m = json.loads((ep / "manifest.json").read_text())
    m["cameras"][0].pop("frame_times")
    m["cameras"][0]["start_time"] = int(receive[0])
    _write_manifest(ep, m)
    pipe = small_pipeline(**{"camera.latency": truth.latency_s})
    ingest(ep.parent, tmp_path / "store", pipe, qa_plots=False)
    frames = Store.open(tmp_path / "store").frames("pts", "main")
    np.testing.assert_allclose(frames["capture_ns"].to_numpy(), truth.capture_ns, atol=2e5)


def test_hardware_timestamps_drive_the_clock(make_episode, tmp_path):
    ep, truth = make_episode("hw", jitter_s=0.012)
    f = pq.read_table(ep / "main.frames.parquet")
    hw = truth.capture_ns - 123_456_789  # camera clock with its own epoch
    pq.write_table(f.append_column("hardware_time", pa.array(hw)), ep / "main.frames.parquet")
    pipe = small_pipeline(**{"camera.latency": truth.latency_s})
    ingest(ep.parent, tmp_path / "store", pipe, qa_plots=False)
    store = Store.open(tmp_path / "store")
    assert store.episode_meta("hw")["cameras"]["main"]["clock"]["source"] == "hardware"
    cap = store.frames("hw", "main")["capture_ns"].to_numpy()
    assert np.max(np.abs(cap - truth.capture_ns)) < 1_500_000  # 12 ms jitter, sub-2 ms clock


def test_two_cameras_each_get_frames_and_latency(make_episode, tmp_path):
    import shutil

    ep, truth = make_episode("two", drop_rate=0.0)
    shutil.copy(ep / "main.mp4", ep / "side.mp4")
    f = pq.read_table(ep / "main.frames.parquet")
    later = f["receive_time"].to_numpy() + 40_000_000  # the side camera's frames arrive 40 ms later
    pq.write_table(pa.table({"receive_time": pa.array(later)}), ep / "side.frames.parquet")
    m = json.loads((ep / "manifest.json").read_text())
    m["cameras"].append({"name": "side", "path": "side.mp4", "frame_times": "side.frames.parquet"})
    _write_manifest(ep, m)
    ingest(ep.parent, tmp_path / "store", small_pipeline(**{"camera.latency": truth.latency_s}), qa_plots=False)
    store = Store.open(tmp_path / "store")
    steps = store.steps("two")
    assert store.episodes()["cameras"].to_pylist() == [["main", "side"]]
    assert store.episodes()["primary_camera"].to_pylist() == ["main"]
    # the same latency on a clock 40 ms later: the side camera's captures look 40 ms later
    d = store.frames("two", "side")["capture_ns"].to_numpy() - store.frames("two", "main")["capture_ns"].to_numpy()
    assert np.all(np.abs(d - 40_000_000) < 1_000_000)
    assert {"side.frame_index", "side.capture_ns", "side.offset_ns"} <= set(steps.column_names)
    assert np.all(steps["side.offset_ns"].to_numpy() >= 0)


def test_dotted_set_keys_map_single_columns(make_episode, tmp_path):
    """`--set robot_log.columns.effector_x=ee_x` (the documented form) lands in the column map."""
    from ltdata.config import parse_set_option

    ep, ref = _reference_steps(make_episode, tmp_path)
    table = pq.read_table(ep / "robot.parquet")
    renamed = {"time": "stamp", "effector_x": "ee_x"}
    pq.write_table(table.rename_columns([renamed.get(c, c) for c in table.column_names]), ep / "robot.parquet")
    f = pq.read_table(ep / "main.frames.parquet")
    pq.write_table(f.rename_columns(["timestamp"]), ep / "main.frames.parquet")
    overrides = parse_set_option(["robot_log.columns.effector_x=ee_x", "robot_log.columns.time=stamp",
                                  "camera.frame_times.columns.receive_time=timestamp"])
    pipe = apply_overrides(small_pipeline(), overrides)
    assert pipe.robot_log.columns == {"effector_x": "ee_x", "time": "stamp"}
    ingest(ep.parent, tmp_path / "mapped", pipe, qa_plots=False)
    _steps_equal(Store.open(tmp_path / "mapped").steps("ep"), ref)
