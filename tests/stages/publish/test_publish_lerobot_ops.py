"""Publish operations: parallel determinism, append, merge, resume, bad input, validate, load."""
# ruff: noqa: F811  (the `store` fixture is imported from test_publish_lerobot_interop and named by the tests)

from __future__ import annotations

import json
import multiprocessing
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

import ltdata
from ltdata.errors import LtdataError
from ltdata.executor import LocalExecutor
from ltdata.formats import lerobot as lerobot_fmt
from ltdata.stages.publish import publish
from tests.support.pipelines import small_pipeline

from .test_publish_lerobot_interop import check_against_store, copy_store, overlapping_spans, store, write_segments  # noqa: F401


def _meta_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.suffix in (".parquet", ".json")}


def test_workers_give_identical_bytes(store, tmp_path):
    one = publish(store.root, tmp_path / "w1", small_pipeline(), executor=LocalExecutor(1))
    two = publish(store.root, tmp_path / "w2", small_pipeline(), executor=LocalExecutor(2))
    assert one.episodes == two.episodes
    a, b = _meta_bytes(tmp_path / "w1"), _meta_bytes(tmp_path / "w2")
    assert a.keys() == b.keys() and len(a) >= 6
    for name in a:
        assert a[name] == b[name], f"{name} differs between --workers 1 and 2"


def test_append_then_merge(store, tmp_path):
    st = copy_store(store, tmp_path / "store")
    spans = overlapping_spans(st)
    first_eps = sorted({s[0] for s in spans})[:2]
    write_segments(st, [s for s in spans if s[0] in first_eps])
    out = tmp_path / "ds"
    first = publish(st.root, out, small_pipeline())
    write_segments(st, spans)  # relabeled: the third episode's segments appear
    report = publish(st.root, out, small_pipeline(), append=True)
    assert report.new_episodes == len(spans) - first.episodes
    assert report.episodes == len(spans)
    assert lerobot_fmt.validate(out) == []
    check_against_store(out, st)
    again = publish(st.root, out, small_pipeline(), append=True)
    assert again.up_to_date and again.episodes == len(spans)

    collect = tmp_path / "collect"
    publish(st.root, collect, small_pipeline(**{"publish.layout": "collect"}))
    merged = tmp_path / "merged"
    result = CliRunner().invoke(_app(), ["merge", str(out), str(collect), "--out", str(merged)])
    assert result.exit_code == 0, result.output
    assert lerobot_fmt.validate(merged) == []
    info = lerobot_fmt.read_info(merged)
    assert info["total_episodes"] == len(spans) + st.runs().num_rows
    check_against_store(merged, st)


def _app():
    from ltdata_cli.main import app

    return app


def _publish_in_child(store_root: str, out: str) -> None:
    publish(store_root, out, small_pipeline())


def test_resume_after_killed_publish(store, tmp_path):
    out = tmp_path / "ds"
    ctx = multiprocessing.get_context("spawn")
    child = ctx.Process(target=_publish_in_child, args=(str(store.root), str(out)))
    child.start()
    partial = tmp_path / ".ds.partial"
    deadline = time.time() + 25
    while time.time() < deadline and not list(partial.glob("pieces/*/result.json")):
        time.sleep(0.05)
    child.kill()
    child.join()
    assert not out.exists(), "a killed publish must not leave a dataset in place"
    assert list(partial.glob("pieces/*/result.json")), "the child finished no store episode before the kill"
    report = publish(store.root, out, small_pipeline())
    assert report.resumed_sources >= 1
    assert not partial.exists()
    clean = tmp_path / "clean"
    publish(store.root, clean, small_pipeline())
    a, b = _meta_bytes(out), _meta_bytes(clean)
    a.pop("meta/ltdata/info.json"), b.pop("meta/ltdata/info.json")
    assert a == b


def test_missing_video_is_rejected_rest_published(store, tmp_path):
    st = copy_store(store, tmp_path / "store")
    victim = st.episode_ids()[1]
    src = st.frame_source(victim, "main")
    raw_copy = tmp_path / "video_gone.mp4"
    meta_path = st.episode_dir(victim) / "episode.json"
    meta = json.loads(meta_path.read_text())
    meta["cameras"]["main"]["source"]["path"] = str(raw_copy)  # points at a file that does not exist
    meta_path.write_text(json.dumps(meta))
    report = publish(st.root, tmp_path / "ds", small_pipeline())
    n_victim = sum(1 for s in overlapping_spans(st) if s[0] == victim)
    assert len(report.rejects) == n_victim
    assert {r.reason for r in report.rejects} == {"missing_file"}
    assert all(str(raw_copy) in r.file for r in report.rejects)
    assert report.episodes == len(overlapping_spans(st)) - n_victim
    assert [r for r in st.rejects("publish")] == report.rejects
    assert lerobot_fmt.validate(tmp_path / "ds") == []
    assert Path(src.path).exists()


def test_segments_store_mismatch(store, tmp_path):
    st = copy_store(store, tmp_path / "store")
    good = overlapping_spans(st)[:2]
    write_segments(st, good + [("no_such_episode", 0, 0, 3, "push it"), (good[0][0], 0, 0, 10_000, "push it")])
    report = publish(st.root, tmp_path / "ds", small_pipeline())
    assert report.episodes == 2
    assert [r.reason for r in report.rejects] == ["store_mismatch", "store_mismatch"]
    assert "no_such_episode" in report.rejects[0].message and "10000" in report.rejects[1].message
    with pytest.raises(LtdataError, match="--strict"):
        publish(st.root, tmp_path / "ds2", small_pipeline(), strict=True)
    (st.root / "segments.parquet").unlink()
    with pytest.raises(LtdataError, match="relabel-join"):
        publish(st.root, tmp_path / "ds3", small_pipeline())


def test_non_integer_rate_refused(store, tmp_path):
    st = copy_store(store, tmp_path / "store")
    info = json.loads((st.root / "store.json").read_text())
    info["control_rate_hz"] = 7.5
    (st.root / "store.json").write_text(json.dumps(info))
    with pytest.raises(LtdataError, match="not an integer"):
        publish(st.root, tmp_path / "ds", small_pipeline())


@pytest.fixture(scope="module")
def published(store, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("valid") / "ds"
    publish(store.root, out, small_pipeline(**{"publish.video_files_size_in_mb": 0.02}))
    return out


def _corrupt(published: Path, tmp_path: Path, how) -> Path:
    import shutil

    dst = tmp_path / "bad"
    shutil.copytree(published, dst)
    how(dst)
    return dst


def _edit_episodes(root: Path, fn) -> None:
    path = root / lerobot_fmt.EPISODES_PATH.format(chunk_index=0, file_index=0)
    rows = pq.read_table(path).to_pylist()
    fn(rows)
    pq.write_table(pa.Table.from_pylist(rows, schema=pq.read_schema(path)), path)


def _edit_info(root: Path, **kw) -> None:
    info = json.loads((root / lerobot_fmt.INFO_PATH).read_text())
    info.update(kw)
    (root / lerobot_fmt.INFO_PATH).write_text(json.dumps(info))


def _shorten_video(root: Path) -> None:
    """Drop the last two frames of the first video file (what a crashed concat leaves)."""
    import av

    path = next((root / "videos").rglob("*.mp4"))
    tmp = path.with_name("short.mp4")
    with av.open(str(path)) as src, av.open(str(tmp), "w") as dst:
        s = src.streams.video[0]
        o = dst.add_stream_from_template(s, opaque=True)
        o.time_base = s.time_base
        packets = [p for p in src.demux(s) if p.dts is not None]
        for p in packets[:-2]:
            p.stream = o
            dst.mux(p)
    tmp.replace(path)


def _bad_timestamps(root: Path) -> None:
    path = root / lerobot_fmt.DATA_PATH.format(chunk_index=0, file_index=0)
    t = pq.read_table(path)
    ts = t.column("timestamp").to_numpy().copy()
    ts[3] += 0.01
    t = t.set_column(t.schema.get_field_index("timestamp"), t.schema.field("timestamp"), pa.array(ts, pa.float32()))
    pq.write_table(t, path)


@pytest.mark.parametrize("how, check", [
    (lambda r: _edit_info(r, total_frames=1), "info"),
    (lambda r: _edit_episodes(
        r, lambda rows: rows[1].update({"dataset_from_index": rows[1]["dataset_from_index"] + 1})), "offsets"),
    (lambda r: _edit_episodes(r, lambda rows: rows[0].update({
        "videos/observation.images.main/from_timestamp":
            rows[0]["videos/observation.images.main/from_timestamp"] + 0.05,
        "videos/observation.images.main/to_timestamp":
            rows[0]["videos/observation.images.main/to_timestamp"] + 0.05})), "video"),
    (_shorten_video, "video"),
    (_bad_timestamps, "timestamp"),
    (lambda r: (r / lerobot_fmt.TASKS_PATH).unlink(), "layout"),
    (lambda r: (r / lerobot_fmt.STATS_PATH).write_text(json.dumps(
        {"observation.state": {"min": [0], "max": [1, 2], "mean": [0, 0], "std": [1, 1]}})), "stats"),
])
def test_validate_catches_corruption(published, tmp_path, how, check):
    assert lerobot_fmt.validate(published) == []
    bad = _corrupt(published, tmp_path, how)
    problems = lerobot_fmt.validate(bad)
    assert problems and check in {p.check for p in problems}, problems
    result = CliRunner().invoke(_app(), ["validate", str(bad)])
    assert result.exit_code == 1


def test_load_store_and_dataset_agree(store, published):
    s, d = ltdata.load(store.root), ltdata.load(published)
    assert (s.kind, d.kind) == ("store", "lerobot")
    assert sorted(s.instructions) == sorted(d.instructions)
    side = lerobot_fmt.read_sidecar(published).to_pylist()
    keys = [f"{r['source_episode_id']}-{r['run']}-{r['first_step']}" for r in side]
    ep_d = d[0]
    i_s = [f"{e.info['episode_id']}-{e.info['run']}-{e.info['first_step']}" for e in s].index(keys[0])
    ep_s = s[i_s]
    assert ep_s.instruction == ep_d.instruction and ep_s.length == ep_d.length
    np.testing.assert_array_equal(ep_s.columns["observation.state"].astype(np.float32),
                                  ep_d.columns["observation.state"])
    a, b = ep_s.frames("main")[2], ep_d.frames("main")[2]
    assert a.shape == b.shape == (180, 320, 3)
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    assert 10 * np.log10(255**2 / max(mse, 1e-9)) > 30
    assert len(ep_d.frames("main")[1:4]) == 3
    with pytest.raises(LtdataError):
        ltdata.load(store.root / "episodes")


def test_lanes_put_episodes_that_share_no_step_on_one_encoder():
    from ltdata.formats.lerobot import lanes
    from ltdata.formats.plan import PlannedEpisode

    def ep(run, a, b):
        return PlannedEpisode(f"{run}-{a}-{b}", "e", run, a, b, "t", "train")

    # plan order: by run, then first step. (0, 0-9) and (0, 5-14) overlap; (0, 10-12) follows the first.
    eps = (ep(0, 0, 9), ep(0, 5, 14), ep(0, 10, 12), ep(0, 13, 20), ep(0, 15, 15), ep(1, 0, 3))
    assert lanes(eps) == [0, 1, 0, 0, 1, 0]
    assert lanes(()) == []


def test_odd_length_episodes_back_to_back_in_one_piece_read_back_exactly(store, tmp_path, monkeypatch):
    started = []
    real_init = lerobot_fmt.VideoPiece.__init__

    def counting_init(self, *args, **kwargs):
        started.append(args[0])
        real_init(self, *args, **kwargs)

    monkeypatch.setattr(lerobot_fmt.VideoPiece, "__init__", counting_init)  # one worker: the pieces are made in-process
    st = copy_store(store, tmp_path / "store")
    spans = []
    for r in st.runs().to_pylist():  # consecutive segments of 3, 5, 4, ... steps: one lane, keyframes at odd frames
        a, k = 0, 0
        while a + 2 < r["n_steps"]:
            b = min(r["n_steps"] - 1, a + (3, 5, 4)[k % 3] - 1)
            spans.append((r["episode_id"], r["run"], a, b, "push the red moon left"))
            a, k = b + 1, k + 1
    write_segments(st, spans)
    out = tmp_path / "ds"
    report = publish(st.root, out, small_pipeline(), executor=LocalExecutor(1))
    assert report.episodes == len(spans) > 6
    assert len(started) == st.episodes().num_rows  # one encoder per store episode, not one per output episode
    assert lerobot_fmt.validate(out, decode=True) == []
    check_against_store(out, st)
