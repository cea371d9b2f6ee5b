"""`ltdata collect --sim`: raw episodes, labels and ground truth, checked against ingest and the family rules."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from ltdata.config import LabelsConfig, Pipeline, apply_overrides, load_pipeline
from ltdata.errors import LtdataError
from ltdata.executor import LocalExecutor
from ltdata.labels.readers import read_label_file
from ltdata.labels.text import clean_text
from ltdata.sim.collect import LABELS_DIR, RAW_DIR, CollectConfig, CollectTruth, collect, noisy_text, success_agreement
from ltdata.stages.ingest import ingest
from ltdata.store import Store

LATENCY = 0.13  # away from the pipeline's 80 ms default, so a fallback cannot pass for an estimate
CFG = CollectConfig(minutes=0.68, episode_minutes=0.34, latency_s=LATENCY, seed=0)  # two 20.4 s episodes


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("collect") / "sim"
    collect(out, CFG, executor=LocalExecutor(2))
    return out


@pytest.fixture(scope="module")
def ingested(collected) -> Store:
    """Ingested at the true latency: the timing of the collected data itself is under test."""
    pipe = apply_overrides(load_pipeline("language_table_sim"), {"camera.latency": LATENCY})
    ingest(collected / RAW_DIR, collected.parent / "store", pipe, qa_plots=False)
    return Store.open(collected.parent / "store")


@pytest.fixture(scope="module")
def ingested_auto(collected) -> Store:
    pipe = apply_overrides(load_pipeline("language_table_sim"), {"camera.latency": "auto"})
    ingest(collected / RAW_DIR, collected.parent / "store_auto", pipe, qa_plots=False)
    return Store.open(collected.parent / "store_auto")


def _episodes(out: Path) -> list[Path]:
    return sorted(p.parent for p in (out / RAW_DIR).glob("*/manifest.json"))


def test_raw_log_camera_and_labels_follow_the_spec(collected):
    eps = _episodes(collected)
    assert [e.name for e in eps] == [eid for eid, _ in CFG.episode_plan()]
    for ep in eps:
        manifest = json.loads((ep / "manifest.json").read_text())
        assert manifest["format"] == "ltdata-raw" and manifest["prompts"]
        assert manifest["extra"]["generator"] == "ltdata.sim.collect"
        truth = CollectTruth.load(ep)
        log = pq.read_table(ep / "robot.parquet")
        t = log.column("time").to_numpy()
        # ~100 Hz, every sample on a physics substep (2 or 3 substeps apart at 240 Hz)
        assert np.isin(t, truth.substep_ns).all()
        gaps = np.unique(np.round(np.diff(t) / 1e9 * 240).astype(int))
        assert set(gaps) <= {2, 3} and abs(np.mean(np.diff(t)) / 1e6 - 10.0) < 0.5
        assert {f"joint_{i}" for i in range(1, 7)} <= set(log.column_names)
        np.testing.assert_allclose(log.column("effector_x").to_numpy(), truth.effector_at(t)[:, 0], atol=1e-12)
        # camera: capture every 8th substep (30 Hz), a few drops, receive = capture + latency + zero-mean jitter
        assert (np.diff(truth.capture_substep) % 8 == 0).all()
        frames = pq.read_table(ep / "rgb.frames.parquet").column("receive_time").to_numpy()
        assert frames.size == truth.capture_ns.size
        delay = (frames - truth.capture_ns) / 1e9 - LATENCY
        assert abs(delay.mean()) < 0.0015 and 0.003 < delay.std() < 0.007
        drops = 1 - truth.capture_ns.size / (truth.capture_substep[-1] // 8 + 1)
        assert 0 < drops < 0.06
        # labels: the native format, frame numbers, short and medium horizon, overlapping
        lf = read_label_file(collected / LABELS_DIR / f"{ep.name}.csv")
        assert not lf.rejects and lf.labels.num_rows == len(truth.labels) <= CFG.labels_per_episode
        assert set(lf.labels.column("unit").to_pylist()) == {"frame"}
        assert {lab["horizon"] for lab in truth.labels} == {"short", "medium"}
        for lab in truth.labels:
            assert 0 <= lab["start_frame"] < lab["end_frame"] < truth.capture_ns.size
            if lab["horizon"] == "medium":
                text = lab["clean_instruction"]
                assert len(lab["conditions"]) in (2, 3) and (" then " in text or " and " in text)
            assert (lab["instruction"] != lab["clean_instruction"]) == lab["noisy"]


def _own_estimates(store: Store) -> dict[str, float]:
    return {p.stem: json.loads(p.read_text())["cameras"]["rgb"]["latency_s"]
            for p in (store.root / "latency").glob("*.json")}


def test_latency_auto_estimates_are_near_the_truth(ingested_auto):
    own = _own_estimates(ingested_auto)
    assert len(own) == 2 and all(abs(v - LATENCY) < 0.04 for v in own.values()), own


def test_latency_auto_within_10ms(ingested_auto):
    for ep in ingested_auto.episodes().to_pylist():
        assert ep["latency_method"] != "fallback" and abs(ep["latency_s"] - LATENCY) < 0.010


def test_synced_steps_match_truth(collected, ingested):
    period = int(1e9 / 10)
    for ep in ingested.episodes().to_pylist():
        truth = CollectTruth.load(collected / RAW_DIR / ep["episode_id"])
        steps = ingested.steps(ep["episode_id"])
        tick = steps.column("time_ns").to_numpy()
        frame = steps.column("rgb.frame_index").to_numpy()
        # frame choice: the latest frame truly captured at or before the tick (the fitted camera
        # clock may move a capture by a fraction of a ms: only ticks that close to a capture may flip)
        want = truth.frame_at(tick)
        near = np.min(np.abs(tick[:, None] - truth.capture_ns[None, :]), axis=1) < 1e6
        assert ((frame == want) | near).all() and (frame == want).mean() > 0.9
        np.testing.assert_array_less(np.abs(steps.column("rgb.capture_ns").to_numpy() - truth.capture_ns[frame]), 1e6)
        eff = np.stack(steps.column("effector_translation").to_numpy(zero_copy_only=False))
        np.testing.assert_allclose(eff, truth.effector_at(tick), atol=1e-3)
        tgt = np.stack(steps.column("effector_target_translation").to_numpy(zero_copy_only=False))
        np.testing.assert_allclose(tgt, truth.target_at(tick), atol=1e-9)
        act = np.stack(steps.column("action").to_numpy(zero_copy_only=False))
        np.testing.assert_allclose(act, truth.target_at(tick + period) - truth.target_at(tick), atol=1e-9)
        assert np.abs(act).max() > 0.005  # the arm did move


def test_success_flags_agree_with_family_rules(collected):
    agree = total = 0
    for ep in _episodes(collected):
        truth = CollectTruth.load(ep)
        a, n = success_agreement(truth)
        agree, total = agree + a, total + n
        flipped = replace(truth, meta={**truth.meta,
                                       "labels": [{**lab, "success": not lab["success"]} for lab in truth.labels]})
        assert success_agreement(flipped)[0] == n - a  # the check does look at the flags
    assert total >= 10 and agree / total >= 0.95


def test_full_flow_collect_ingest_relabel_publish(collected, ingested, tmp_path):
    from ltdata.stages.publish import publish
    from ltdata.stages.relabel_join import relabel_join

    labels = sorted((collected / LABELS_DIR).glob("*.csv"))
    n_labels = sum(len(CollectTruth.load(collected / RAW_DIR / p.stem).labels) for p in labels)
    report = relabel_join(ingested.root, labels, Pipeline(labels=LabelsConfig()))
    segments = ingested.segments()
    assert segments is not None and segments.num_rows >= n_labels // 2
    assert all(r.reason in ("too_short", "spans_gap") for r in report.rejects)
    pipe = load_pipeline("language_table_sim")
    publish(ingested.root, tmp_path / "lerobot", pipe)
    info = json.loads((tmp_path / "lerobot" / "meta" / "info.json").read_text())
    assert info["fps"] == 10 and info["total_episodes"] == segments.num_rows
    assert "observation.images.rgb" in info["features"]


def test_deterministic_across_workers_and_resumed(tmp_path):
    cfg = CollectConfig(minutes=0.1, episode_minutes=0.05, seed=4, labels_per_episode=4)
    collect(tmp_path / "a", cfg)
    collect(tmp_path / "b", cfg, executor=LocalExecutor(2))
    names = ["manifest.json", "robot.parquet", "rgb.mp4", "rgb.frames.parquet", "truth.json"]
    a, b = tmp_path / "a", tmp_path / "b"
    for eid, _ in cfg.episode_plan():
        for name in names:
            assert (a / RAW_DIR / eid / name).read_bytes() == (b / RAW_DIR / eid / name).read_bytes(), name
        assert (a / LABELS_DIR / f"{eid}.csv").read_bytes() == (b / LABELS_DIR / f"{eid}.csv").read_bytes()
    again = collect(tmp_path / "a", cfg)
    assert all(e.resumed for e in again.episodes)
    other = collect(tmp_path / "a", replace(cfg, latency_s=0.1))  # a changed setting redoes the episodes
    assert not any(e.resumed for e in other.episodes)


def test_bad_settings_are_refused():
    for bad in (dict(fps=25.0), dict(width=321), dict(minutes=0.0), dict(drop_rate=0.7), dict(block_set="BLOCK_9")):
        with pytest.raises(LtdataError):
            CollectConfig(**bad).validate()
    assert [d for _, d in CollectConfig(minutes=25, episode_minutes=10).episode_plan()] == [500.0, 500.0, 500.0]


def test_noisy_text_keeps_what_cleaning_keeps():
    rng = np.random.default_rng(0)
    text = "push the red moon to the blue cube"
    noisy = {noisy_text(text, rng) for _ in range(60)}
    assert text not in noisy and len(noisy) > 20
    cleaned = {clean_text(n) for n in noisy}
    assert text in cleaned  # punctuation-only noise cleans away
    assert any(c != text for c in cleaned)  # typos stay, as in the paper


def test_cli_collect_sim_and_robot_dispatch(tmp_path):
    from ltdata_cli.main import app

    runner = CliRunner()
    res = runner.invoke(app, ["collect", "--sim", "--out", str(tmp_path / "c"), "--minutes", "0.04",
                              "--size", "640x360", "--labels", "4", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["episodes"] == 1 and summary["frames"] > 50
    from ltdata.sources.video import probe_video

    video = probe_video(tmp_path / "c" / RAW_DIR / "sim-s0-e0000" / "rgb.mp4")
    assert (video.width, video.height) == (640, 360)
    assert runner.invoke(app, ["collect", "--out", str(tmp_path / "x")]).exit_code == 2
    res = runner.invoke(app, ["collect", "--robot", "sim", "--out", str(tmp_path / "r"), "--minutes", "2"])
    assert res.exit_code == 2 and "only apply to --sim" in res.output
    res = runner.invoke(app, ["collect", "--robot", "sim", "--out", str(tmp_path / "r"), "--teleop", "bogus"])
    assert res.exit_code == 2 and "--teleop must be web or keyboard" in res.output
