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


def _rendered_off_a_regular_clock(times_ns: np.ndarray) -> bool:
    """Whether a starved sim rendered (or stamped) 6+ consecutive frames over 35 % of a period off the best
    regular clock through those times (what ingest's frame clock rejects as `clock_slip`)."""
    slot = np.arange(len(times_ns))
    line = np.polyval(np.polyfit(slot, times_ns, 1), slot)
    period = np.median(np.diff(times_ns))
    off = np.abs(times_ns - line) > 0.35 * period
    run = best = 0
    for o in off:
        run = run + 1 if o else 0
        best = max(best, run)
    return best >= 6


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
    # gaps are reported (a starved shared CPU can stall the sim for > 50 ms); nothing else may be, unless
    # the sim itself rendered a run of frames far off any regular 30 Hz clock: then ingest must say so
    captured = np.array(result.capture_ns["left"], dtype=np.float64)
    received = pq.read_table(episode / "main.frames.parquet")["receive_time"].to_numpy().astype(np.float64)
    if _rendered_off_a_regular_clock(captured) or _rendered_off_a_regular_clock(received):
        assert [r.reason for r in report.rejects] == ["clock_slip"], report.rejects
        return
    assert not [r for r in report.rejects if r.reason not in ("frame_gap", "robot_gap")], report.rejects
    store = Store.open(tmp_path / "store")
    (eid,) = store.episodes()["episode_id"].to_pylist()
    steps = store.steps(eid)
    assert steps.num_rows >= 25  # ~3.5 s of 10 Hz ticks
    frames = pq.read_table(episode / "main.frames.parquet")["receive_time"].to_numpy()
    fps = (len(frames) - 1) / ((frames[-1] - frames[0]) / 1e9)
    assert 12 < fps < 36
    # ingest's capture times (fitted receive clock - 80 ms) land on the times the sim rendered
    table = store.frames(eid, "main")
    assert table.num_rows == len(captured) == len(frames)
    err_ms = (table["capture_ns"].to_numpy() - captured) / 1e6
    # (within a frame period: a starved sim renders off its 30 Hz grid, and ingest fits a regular clock;
    # unloaded, the median error is a few ms)
    assert np.median(np.abs(err_ms)) < 33 and np.abs(err_ms).max() < 100
    # every step's chosen frame was captured no later than the step
    assert np.all(steps["main.capture_ns"].to_numpy() <= steps["time_ns"].to_numpy())


# ---------------------------------------------------------------------------- `ltdata collect --robot` on the CLI

def test_collect_robot_records_without_reading_the_terminal(tmp_path):
    from ltdata_cli.main import app
    from typer.testing import CliRunner

    raw = tmp_path / "raw"
    res = CliRunner().invoke(app, ["collect", "--robot", "sim", "--no-terminal", "--port", "0", "--duration", "1",
                                   "--out", str(raw)], input="")
    assert res.exit_code == 0, res.output
    assert "type an instruction" not in res.output  # no terminal console: an empty stdin did not end the session
    (episode,) = [p for p in raw.iterdir() if not p.name.startswith(".")]  # .sessions/ holds the session log
    assert read_manifest(episode).robot_id == "sim0" and (episode / "robot.parquet").is_file()
    res = CliRunner().invoke(app, ["collect", "--robot", "sim", "--no-terminal", "--teleop", "keyboard", "--out",
                                   str(tmp_path / "kb")])
    assert res.exit_code == 2 and "--teleop keyboard reads its keys from this terminal" in res.output, res.output
    assert not (tmp_path / "kb").exists()


def test_collect_robot_help_is_the_recorders_not_the_simulators():
    from ltdata_cli.main import app
    from typer.testing import CliRunner

    for argv in (["collect", "--robot", "--help"], ["collect", "--help", "--robot", "xarm:10.0.0.9"],
                 ["collect", "--robot=sim", "--help"]):
        res = CliRunner().invoke(app, argv)
        assert res.exit_code == 0, (argv, res.output)
        assert res.output.startswith("Usage: ltdata collect --robot [OPTIONS]"), (argv, res.output)
        for flag in ("--teleop", "--camera", "--no-terminal", "--duration"):
            assert flag in res.output, (argv, flag)
        for sim_flag in ("--minutes", "--noisy-share", "--block-set", "--keep-failures"):
            assert sim_flag not in res.output, (argv, sim_flag)
    res = CliRunner().invoke(app, ["collect", "--help"])
    text = " ".join(res.output.split())  # help text is wrapped at the terminal width
    assert res.exit_code == 0 and "--minutes" in text and "`ltdata collect --robot --help` lists them" in text
