"""Every bad-input case: a reject naming file, record and reason; the batch goes on; --strict stops."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ltdata.errors import LtdataError
from ltdata.stages.ingest import ingest
from ltdata.store import Store
from tests.support.pipelines import small_pipeline


def _rewrite_log(ep_dir, fn):
    path = ep_dir / "robot.parquet"
    table = pq.read_table(path)
    pq.write_table(fn(table), path)


def _set_col(table, name, values):
    return table.set_column(table.column_names.index(name), name, pa.array(values))


def _set_times(table, change):
    """The log with its `time` column replaced by change(times)."""
    return _set_col(table, "time", change(table["time"].to_numpy()))


def _ingest_one_bad(make_episode, tmp_path, corrupt):
    """A batch of one good and one corrupted episode: the good one lands, the bad one is a reject."""
    good, _ = make_episode("good")
    bad, _ = make_episode("bad", seed=3)
    corrupt(bad)
    report = ingest(good.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    assert report.episodes == 1, [str(r) for r in report.rejects]
    store = Store.open(tmp_path / "store")
    assert store.episode_ids() == ["good"]
    rejects = [r for r in store.rejects("ingest") if "/bad" in r.file]
    assert rejects, "the bad episode must be in the reject report"
    return rejects


CASES = {
    "missing_video": (lambda d: (d / "main.mp4").unlink(), "missing_file", "main.mp4"),
    "missing_log": (lambda d: (d / "robot.parquet").unlink(), "missing_file", "robot.parquet"),
    "unreadable_log": (lambda d: (d / "robot.parquet").write_bytes(b"not parquet at all"), "unreadable",
                       "robot.parquet"),
    "truncated_video": (lambda d: (d / "main.mp4").write_bytes((d / "main.mp4").read_bytes()[:3000]),
                        "corrupt_container", "main.mp4"),
    "garbage_video": (lambda d: (d / "main.mp4").write_bytes(b"\x00" * 5000), "corrupt_container", "main.mp4"),
    "sidecar_count": (
        lambda d: pq.write_table(pq.read_table(d / "main.frames.parquet").slice(0, 10), d / "main.frames.parquet"),
        "frame_count_mismatch", "main.frames.parquet",
    ),
    # more rows out of order than robot_log.max_unordered_share (a stray row is dropped, see test_ingest_clock_times.py)
    "duplicate_time": (
        lambda d: _rewrite_log(d, lambda t: _set_times(t, lambda x: np.r_[x[:5], np.repeat(x[4], 20), x[25:]])),
        "duplicate_time", "robot.parquet",
    ),
    "non_monotonic": (
        lambda d: _rewrite_log(d, lambda t: _set_times(t, lambda x: np.r_[x[:50], x[50:100][::-1], x[100:]])),
        "non_monotonic_time", "robot.parquet",
    ),
    "missing_column": (lambda d: _rewrite_log(d, lambda t: t.drop_columns(["target_y"])), "missing_column",
                       "robot.parquet"),
    "implausible_unit": (
        lambda d: (
            _rewrite_log(d, lambda t: _set_col(t, "time", t["time"].to_numpy() // 7_000_000)),
            _set_manifest(d, time_unit="auto"),
        ),
        "implausible_time_unit", "robot.parquet",
    ),
    "no_overlap": (
        lambda d: _rewrite_log(d, lambda t: _set_col(t, "time", t["time"].to_numpy() - 3600 * 10**9)),
        "no_overlap", "manifest.json",
    ),
    "too_short": (lambda d: _rewrite_log(d, lambda t: t.slice(0, 40)), "too_short", "manifest.json"),
    "bad_manifest": (lambda d: (d / "manifest.json").write_text("{not json"), "bad_manifest", "manifest.json"),
}


def _set_manifest(d, **kw):
    m = json.loads((d / "manifest.json").read_text())
    m.update(kw)
    (d / "manifest.json").write_text(json.dumps(m))


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_rejected_with_reason(case, make_episode, tmp_path):
    corrupt, reason, file_part = CASES[case]
    rejects = _ingest_one_bad(make_episode, tmp_path, corrupt)
    assert any(r.reason == reason and file_part in r.file for r in rejects), [str(r) for r in rejects]
    assert all(r.stage == "ingest" and r.message for r in rejects)


def test_zero_frame_video(make_episode, tmp_path):
    import av

    def corrupt(d):
        (d / "main.mp4").unlink()
        with av.open(str(d / "main.mp4"), "w") as c:
            s = c.add_stream("libx264", rate=30)
            s.width, s.height, s.pix_fmt = 64, 64, "yuv420p"
            c.start_encoding()
        pq.write_table(pa.table({"receive_time": pa.array([], pa.int64())}), d / "main.frames.parquet")

    rejects = _ingest_one_bad(make_episode, tmp_path, corrupt)
    assert any(r.reason == "no_frames" and "main.mp4" in r.file for r in rejects), [str(r) for r in rejects]


def test_nan_rows_are_dropped_and_reported(make_episode, tmp_path):
    ep, _ = make_episode("nan")

    def put_nan(t):
        x = t["effector_x"].to_numpy().copy()
        x[[100, 101]] = np.nan
        y = t["target_y"].to_numpy().copy()
        y[200] = np.inf
        return _set_col(_set_col(t, "effector_x", x), "target_y", y)

    _rewrite_log(ep, put_nan)
    report = ingest(ep.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    assert report.episodes == 1
    rows = {r.record for r in report.rejects if r.reason == "non_finite"}
    assert rows == {"row 100", "row 101", "row 200"}


def test_strict_stops_at_first_reject(make_episode, tmp_path):
    good, _ = make_episode("good")
    bad, _ = make_episode("bad", seed=3)
    (bad / "main.mp4").unlink()
    with pytest.raises(LtdataError, match="missing_file"):
        ingest(good.parent, tmp_path / "store", small_pipeline(), strict=True, qa_plots=False)


def test_directory_without_manifest_is_noted_not_an_error(make_episode, tmp_path):
    good, _ = make_episode("good")
    (good.parent / "stray").mkdir()
    (good.parent / "stray" / "notes.txt").write_text("hi")
    report = ingest(good.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    assert report.episodes == 1 and report.rejected_episodes == 0
    assert any("stray" in r.file and r.reason == "not_an_episode" for r in report.rejects)
    strict = ingest(good.parent, tmp_path / "store2", small_pipeline(), strict=True, qa_plots=False)
    assert strict.episodes == 1  # --strict does not stop at a folder that is not an episode


def test_duplicate_episode_id_is_rejected(make_episode, tmp_path):
    a, _ = make_episode("a")
    shutil.copytree(a, a.parent / "a_copy")
    report = ingest(a.parent, tmp_path / "store", small_pipeline(), qa_plots=False)
    assert report.episodes == 1
    dup = [r for r in report.rejects if r.reason == "duplicate_episode"]
    assert len(dup) == 1 and "a_copy" in dup[0].file and str(a) in dup[0].message
    assert Store.open(tmp_path / "store").episodes()["raw_dir"].to_pylist() == [str(a)]
