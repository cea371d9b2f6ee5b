"""`--camera-latency auto` on episodes an independent recorder wrote (tests/support/realstyle.py: sensor
noise on the measured effector, an arm lagging its command, B-frames, other column names): right
within its stated standard error, aggregates of confident episodes only, and a fallback that says so."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.config import apply_overrides, load_pipeline
from ltdata.stages.ingest import LATENCY_DIR, ingest
from ltdata.store import Store
from tests.support.frame_truth import frame_ok
from tests.support.realstyle import PIPELINE_OVERRIDES, RealStyleTruth, write_corpus

LATENCY = 0.12  # one camera, one latency, away from the 80 ms default


def _pipeline(**kw):
    return apply_overrides(load_pipeline("language_table_real"),
                           {**PIPELINE_OVERRIDES, "camera.width": 320, "camera.height": 180, **kw})


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """Two 30 s episodes of one robot and camera (moov at the end, then at the front). Read-only."""
    raw = tmp_path_factory.mktemp("realstyle")
    write_corpus(raw, 2, seed=5, latency_range=(LATENCY, LATENCY), prefix="rec", robot_ids=["arm-t"], duration_s=30.0,
                 width=320, height=180)
    return raw


def _copy(src: Path, dst_root: Path, name: str, still: bool = False) -> Path:
    """A copy of an episode under a new id; `still`: its robot log says the arm never moved."""
    dst = dst_root / name
    shutil.copytree(src, dst)
    m = json.loads((dst / "manifest.json").read_text())
    m["episode_id"] = name
    (dst / "manifest.json").write_text(json.dumps(m))
    if still:
        log = pq.read_table(dst / "arm_state.parquet")
        for col in ("ee_x", "ee_y"):
            log = log.set_column(log.column_names.index(col), col, pa.array(np.full(log.num_rows, log[col][0].as_py())))
        pq.write_table(log, dst / "arm_state.parquet")
    return dst


def test_auto_latency_is_right_within_its_stated_error(recorded, tmp_path):
    report = ingest(recorded, tmp_path / "store", _pipeline(**{"camera.latency": "auto"}), qa_plots=True)
    assert report.episodes == 2
    store = Store.open(tmp_path / "store")
    for lat in report.latencies:
        eid = lat["episode_id"]
        err = abs(lat["latency_s"] - LATENCY)
        assert lat["method"] == "estimated" and err <= 0.010, lat
        assert err <= 3 * lat["stderr_s"] and lat["stderr_s"] <= 0.005
        assert store.episode_meta(eid)["cameras"]["cam0"]["latency"]["why"].startswith("own estimate")
        # the frames chosen are the truly captured ones (+-1 only across a capture within 2 ms)
        cap = RealStyleTruth.load(recorded / eid).capture_ns
        steps = store.steps(eid)
        ticks, picked = steps["time_ns"].to_numpy(), steps["cam0.frame_index"].to_numpy()
        assert np.all(frame_ok(cap, ticks, picked))
        assert (store.episode_dir(eid) / "sync_qa.png").stat().st_size > 1000


def test_an_episode_that_cannot_estimate_gets_the_aggregate_of_confident_ones(recorded, tmp_path):
    raw = tmp_path / "raw"
    for ep in sorted(p for p in recorded.iterdir() if p.is_dir()):
        _copy(ep, raw, ep.name)
    _copy(recorded / "rec000", raw, "still", still=True)  # same robot and camera, nothing to estimate from
    report = ingest(raw, tmp_path / "store", _pipeline(**{"camera.latency": "auto"}), qa_plots=False)
    chosen = {lat["episode_id"]: lat for lat in report.latencies}
    still = chosen["still"]
    assert still["method"] == "aggregate" and abs(still["latency_s"] - LATENCY) <= 0.005
    assert "2 confident episode(s) of robot arm-t" in still["why"] and still["estimate_s"] is None
    assert {chosen[e]["method"] for e in ("rec000", "rec001")} == {"estimated"}
    assert not [r for r in report.rejects if r.reason == "latency_fallback"]


def test_nothing_confident_uses_the_default_and_warns(recorded, tmp_path):
    raw = tmp_path / "raw"
    _copy(recorded / "rec001", raw, "alone", still=True)
    out = tmp_path / "store"
    dotted = [f"--set={k}.{c}={v}" for k, m in PIPELINE_OVERRIDES.items() if isinstance(m, dict) for c, v in m.items()]
    args = ["ingest", str(raw), "--out", str(out), "--camera-latency", "auto", *dotted,
            "--set", "camera.width=320", "--set", "camera.height=180"]
    result = CliRunner().invoke(app, args, env={"COLUMNS": "40"})
    assert result.exit_code == 0, result.output
    assert "latency_fallback" in result.output and "alone/cam0" in result.output
    store = Store.open(out)
    assert store.episodes()["latency_method"].to_pylist() == ["fallback"]
    warn = [r for r in store.rejects("ingest") if r.reason == "latency_fallback"]
    assert len(warn) == 1 and "no confident episode of robot arm-t camera cam0" in warn[0].message
    assert store.episode_meta("alone")["cameras"]["cam0"]["latency"]["latency_s"] == 0.08
    assert (store.episode_dir("alone") / "sync_qa.png").exists()


def test_a_manifest_latency_wins_and_is_not_estimated(recorded, tmp_path):
    ep = _copy(recorded / "rec000", tmp_path / "raw", "given")
    m = json.loads((ep / "manifest.json").read_text())
    m["cameras"][0]["latency_ms"] = 119.5
    (ep / "manifest.json").write_text(json.dumps(m))
    for latency in ("auto", "0.08"):
        pipe = _pipeline(**{"camera.latency": latency})
        report = ingest(ep.parent, tmp_path / f"store_{latency}", pipe, qa_plots=False)
        (lat,) = report.latencies
        assert (lat["method"], lat["latency_s"]) == ("manifest", 0.1195)
    cached = json.loads((tmp_path / "store_auto" / LATENCY_DIR / "given.json").read_text())
    assert cached["cameras"] == {}  # nothing decoded for a camera whose latency is given
