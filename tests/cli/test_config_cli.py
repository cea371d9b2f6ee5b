"""Pipeline definitions (strict keys, overrides) and the CLI surface."""

from __future__ import annotations

import json

import pytest
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.config import apply_overrides, bundled_pipelines, load_pipeline, parse_set_option
from ltdata.errors import LtdataError

runner = CliRunner()


def test_bundled_pipelines_load():
    assert {"language_table_real", "language_table_sim"} <= set(bundled_pipelines())
    real = load_pipeline("language_table_real")
    assert (real.robot_log.rate_hz, real.camera.rate_hz) == (100.0, 30.0)
    assert (real.camera.width, real.camera.height) == (640, 360)
    assert (real.sync.control_rate_hz, real.output.image_width, real.output.image_height) == (5.0, 320, 180)
    assert real.camera_latency() == pytest.approx(0.08)
    assert load_pipeline("language_table_sim").sync.control_rate_hz == 10.0


def test_unknown_keys_are_errors(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text('name = "x"\n[sync]\ncontrol_rate = 5\n')
    with pytest.raises(LtdataError, match="unknown key.*control_rate"):
        load_pipeline(p)
    p.write_text('[sync]\ncontrol_rate_hz = "fast"\n')
    with pytest.raises(LtdataError, match="expected a number"):
        load_pipeline(p)
    p.write_text('[sync]\nframe_choice = "middle"\n')
    with pytest.raises(LtdataError, match="not one of"):
        load_pipeline(p)
    with pytest.raises(LtdataError, match="unknown pipeline"):
        load_pipeline("no_such_pipeline")


def test_overrides():
    pipe = apply_overrides(load_pipeline("language_table_real"),
                           parse_set_option(["sync.control_rate_hz=10", "camera.latency=auto"]))
    assert pipe.sync.control_rate_hz == 10.0 and pipe.camera_latency() is None
    with pytest.raises(LtdataError, match="unknown key"):
        apply_overrides(pipe, {"sync.nope": 1})


def test_help_lists_the_stages():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for cmd in ("ingest", "demo", "pipelines"):
        assert cmd in result.output


def test_cli_ingest_json_and_errors(raw_corpus, tmp_path):
    raw, _ = raw_corpus
    result = runner.invoke(app, ["ingest", str(raw), "--out", str(tmp_path / "s"), "--set", "camera.width=320",
                                 "--no-qa", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["episodes"] == 3 and summary["steps"] > 100
    bad = runner.invoke(app, ["ingest", str(raw), "--out", str(tmp_path / "s2"), "--set", "sync.bogus=1"])
    assert bad.exit_code == 2 and "unknown key" in bad.output and "Traceback" not in bad.output
    missing = runner.invoke(app, ["ingest", str(tmp_path / "nope"), "--out", str(tmp_path / "s3")])
    assert missing.exit_code == 3 and "not found" in missing.output  # input, not usage
