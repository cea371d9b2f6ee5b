"""A recorded simulated session driven through the web console (loopback urllib) ingests cleanly
and its timings agree with what the runner saw."""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.request

import numpy as np
import pyarrow.parquet as pq

from ltdata.config import load_pipeline
from ltdata.robot.setup import RunSpec, run_session
from ltdata.robot.teleop import TeleopInput
from ltdata.sources.raw import read_manifest
from ltdata.stages.ingest import ingest
from ltdata.store import Store


def _post(url: str, body: dict, token: str) -> dict:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json", "X-Ltdata-Token": token})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return {"status": exc.code, **json.loads(exc.read())}


def test_web_teleop_recording_ingests_with_consistent_timings(tmp_path):
    seen: dict = {}

    def drive(session, operator, web):
        token = web.server.guard.token
        base = f"http://127.0.0.1:{web.server.port}/"
        get = lambda path: urllib.request.Request(base + path, headers={"X-Ltdata-Token": token})  # noqa: E731
        browser = urllib.request.build_opener(urllib.request.HTTPCookieProcessor())
        with browser.open(web.url, timeout=10) as r:  # the printed URL: token -> cookie -> the page
            assert b"instruction" in r.read() and r.url == base
        with urllib.request.urlopen(get("frame/left.jpg"), timeout=10) as r:
            assert r.headers["Content-Type"] == "image/jpeg" and r.read()[:2] == b"\xff\xd8"
        assert _post(base + "api/instruct", {"robot": "left", "text": "push the red moon up"}, token)["ok"]
        assert _post(base + "api/instruct", {"robot": "nobody", "text": "x"}, token)["status"] == 400
        for _ in range(12):  # hold "right" for ~1.2 s, resent every 100 ms like the page does
            assert _post(base + "api/teleop", {"robot": "left", "vx": 0, "vy": 1}, token)["ok"]
            time.sleep(0.1)
        st = json.loads(urllib.request.urlopen(get("api/status"), timeout=10).read())
        seen["status"] = st
        seen["runner"] = session.robots["left"]

    spec = RunSpec(robots=["left=sim"], cameras=["sim"], policy="teleop", rate_hz=10.0, seed=3, family=None,
                   teleop_speed_m_s=0.1)
    result = run_session(spec, record_dir=tmp_path / "raw", operator_name="tester", web_port=0, terminal=False,
                         duration_s=4.0, teleop=TeleopInput(), prompts=True, say=lambda s: None, on_started=drive)
    st = seen["status"]
    assert st["teleop"] and st["prompt"] and st["robots"][0]["instruction"] == "push the red moon up"
    (episode,) = result.episodes
    raw = read_manifest(episode)
    assert raw.operator == "tester" and raw.prompts and raw.robot_id == "left"
    assert [e["text"] for e in raw.extra["instruction_timeline"]] == ["push the red moon up"]
    assert raw.extra["control_rate_hz"] == 10.0 and raw.extra["dropped_frames"] == 0

    log = pq.read_table(episode / "robot.parquet")
    t = log["time"].to_numpy()
    assert np.all(np.diff(t) > 0)
    rate = (len(t) - 1) / ((t[-1] - t[0]) / 1e9)
    assert 15 < rate < 140  # ~100 Hz state and commands (fewer when a shared CPU starves the sim)
    y = log["target_y"].to_numpy()
    assert y.max() - y[0] > 0.05  # teleop moved the arm right

    # ingest reads it unchanged, with the sim pipeline (latency 80 ms = the sim camera's)
    pipeline = load_pipeline("language_table_sim")
    report = ingest(tmp_path / "raw", tmp_path / "store", pipeline, qa_plots=False)
    # gaps are reported (a starved shared CPU can stall the sim for > 50 ms); nothing else may be
    assert not [r for r in report.rejects if r.reason not in ("frame_gap", "robot_gap")], report.rejects
    store = Store.open(tmp_path / "store")
    (eid,) = store.episodes()["episode_id"].to_pylist()
    steps = store.steps(eid)
    assert steps.num_rows >= 25  # ~3.5 s of 10 Hz ticks
    frames = pq.read_table(episode / "main.frames.parquet")["receive_time"].to_numpy()
    fps = (len(frames) - 1) / ((frames[-1] - frames[0]) / 1e9)
    assert 12 < fps < 36
    # ingest's capture times (fitted receive clock - 80 ms) land on the times the sim rendered
    captured = np.array(result.capture_ns["left"])
    table = store.frames(eid, "main")
    assert table.num_rows == len(captured) == len(frames)
    err_ms = (table["capture_ns"].to_numpy() - captured) / 1e6
    # (within a frame period: a starved sim renders off its 30 Hz grid, and ingest fits a regular clock;
    # unloaded, the median error is a few ms)
    assert np.median(np.abs(err_ms)) < 33 and np.abs(err_ms).max() < 100
    # every step's chosen frame was captured no later than the step
    assert np.all(steps["main.capture_ns"].to_numpy() <= steps["time_ns"].to_numpy())
