"""Robot-log and frame times that lie: declared units that imply an implausible rate, clock jumps of
days, rows out of time order. Each is a reject with its own reason (or, for a few stray rows, only
those rows dropped and reported), found before anything sized by the time span is allocated."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ltdata.stages.ingest import ingest
from ltdata.store import Store
from tests.support.pipelines import small_pipeline

DAYS_11_6 = 10**15  # ns: the +11.6-day jump that once took 5 min and 5.4 GB


def _set_time(path, fn, column="time"):
    table = pq.read_table(path)
    i = table.column_names.index(column)
    pq.write_table(table.set_column(i, column, pa.array(fn(table[column].to_numpy().copy()))), path)


def _manifest(ep, **kw):
    m = json.loads((ep / "manifest.json").read_text())
    m.update(kw)
    (ep / "manifest.json").write_text(json.dumps(m))


def _row_rejects(report):
    return [(r.record, r.reason) for r in report.rejects if r.file.endswith("robot.parquet")]


def _only(report, reason):
    found = [r for r in report.rejects if r.reason == reason]
    assert found, [str(r) for r in report.rejects]
    return found


@pytest.mark.parametrize("declared,scale", [("ms", 1), ("ns", 10**-6)], ids=["ns-declared-ms", "ms-declared-ns"])
def test_a_declared_unit_with_an_implausible_rate_is_named(make_episode, tmp_path, declared, scale):
    ep, _ = make_episode("u")
    if scale != 1:  # times really in ms, declared ns
        _set_time(ep / "robot.parquet", lambda t: (t * scale).astype(np.int64))
        _set_time(ep / "main.frames.parquet", lambda t: (t * scale).astype(np.int64), "receive_time")
    _manifest(ep, time_unit=declared)
    report = ingest(ep.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    assert report.episodes == 0
    bad = _only(report, "implausible_time_unit")[0]
    assert bad.file.endswith("robot.parquet") and f"declared time unit {declared!r}" in bad.message
    assert "look like" in bad.message and not any(r.reason == "no_overlap" for r in report.rejects)


@pytest.mark.parametrize("where", ["robot", "camera", "both"])
def test_a_clock_jump_of_days_is_a_reject_not_a_grid(make_episode, tmp_path, where):
    ep, _ = make_episode("jump", duration_s=6.0)
    if where in ("robot", "both"):
        _set_time(ep / "robot.parquet", lambda t: np.where(np.arange(t.size) >= 300, t + DAYS_11_6, t))
    if where in ("camera", "both"):
        _set_time(ep / "main.frames.parquet", lambda t: np.where(np.arange(t.size) >= 90, t + DAYS_11_6, t),
                  "receive_time")
    report = ingest(ep.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    assert report.episodes == 0
    bad = _only(report, "implausible_span")[0]
    assert "11.6 days" in bad.message and "largest jump" in bad.message
    assert bad.file.endswith("robot.parquet" if where != "camera" else "main.frames.parquet")


def test_one_row_jumped_ahead_loses_only_that_row(make_episode, tmp_path):
    ep, _ = make_episode("one")
    _set_time(ep / "robot.parquet", lambda t: np.where(np.arange(t.size) == 200, t + DAYS_11_6, t))
    report = ingest(ep.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    assert report.episodes == 1
    assert _row_rejects(report) == [("row 200", "non_monotonic_time")]


def test_one_swapped_pair_of_rows_drops_one_row_and_reports_it(make_episode, tmp_path):
    ep, _ = make_episode("swap")
    ingest(ep.parent, tmp_path / "ref", small_pipeline(), qa_plots=False)
    table = pq.read_table(ep / "robot.parquet")
    order = np.arange(table.num_rows)
    order[[150, 151]] = [151, 150]
    pq.write_table(table.take(pa.array(order)), ep / "robot.parquet")
    report = ingest(ep.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    assert report.episodes == 1
    dropped = [r for r in report.rejects if r.file.endswith("robot.parquet")]
    assert len(dropped) == 1 and dropped[0].reason == "non_monotonic_time"
    assert dropped[0].record in ("row 150", "row 151")
    store = Store.open(tmp_path / "store")
    assert store.episode_meta("swap")["robot_log"]["rows"] == table.num_rows - 1
    ref = Store.open(tmp_path / "ref").steps("swap")
    assert store.steps("swap")["time_ns"].to_pylist() == ref["time_ns"].to_pylist()


def test_a_repeated_row_is_a_duplicate_row_not_a_lost_episode(make_episode, tmp_path):
    ep, _ = make_episode("dup")
    table = pq.read_table(ep / "robot.parquet")
    order = np.insert(np.arange(table.num_rows), 100, 99)  # row 99 logged twice
    pq.write_table(table.take(pa.array(order)), ep / "robot.parquet")
    report = ingest(ep.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    assert report.episodes == 1
    assert _row_rejects(report) == [("row 100", "duplicate_time")]


def test_more_than_the_allowed_share_out_of_order_rejects_the_episode(make_episode, tmp_path):
    ep, _ = make_episode("many")
    _set_time(ep / "robot.parquet", lambda t: np.concatenate([t[:100], t[100:160][::-1], t[160:]]))
    report = ingest(ep.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    assert report.episodes == 0
    bad = _only(report, "non_monotonic_time")[0]
    assert "robot_log.max_unordered_share" in bad.message
    lenient = small_pipeline(**{"robot_log.max_unordered_share": 0.2})
    assert ingest(ep.parent, tmp_path / "lenient", lenient, qa_plots=False).episodes == 1
