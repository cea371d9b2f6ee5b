"""The executor options every batch command shares (cli/common.py) and the pipeline's [executor] section:
the flags win over the section, the section never enters a fingerprint or a store, and `--executor ray`
without Ray installed is one line naming the extra."""

from __future__ import annotations

import sys

import pytest
from ltdata_cli.common import build_executor
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.config import apply_overrides, load_pipeline
from ltdata.errors import UsageError
from ltdata.executor import LocalExecutor
from ltdata.files import fingerprint

runner = CliRunner()


def test_the_pipelines_executor_section_is_read_and_the_flags_win(tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_text('[executor]\nkind = "local"\nworkers = 3\n')
    section = load_pipeline(toml).executor
    chosen = build_executor(None, None, None, section)
    assert isinstance(chosen, LocalExecutor) and chosen.workers == 3
    assert build_executor(None, None, 2, section).workers == 2  # --workers 2 wins
    assert build_executor(None, None, None).workers == 1  # no section, no flag: one local worker
    with pytest.raises(UsageError, match="--ray-address only applies with --executor ray"):
        build_executor("local", "auto", None)
    with pytest.raises(UsageError, match="--executor 'dask': choose local or ray"):
        build_executor("dask", None, None)
    toml.write_text('[executor]\nkind = "dask"\n')
    with pytest.raises(UsageError, match="not one of"):
        load_pipeline(toml)


def test_the_executor_section_stays_out_of_fingerprints_and_stores():
    plain = load_pipeline("language_table_real")
    on_ray = apply_overrides(plain, {"executor.kind": "ray", "executor.ray_address": "auto", "executor.workers": 8})
    assert (on_ray.executor.kind, on_ray.executor.workers) == ("ray", 8)
    assert "executor" not in on_ray.to_dict() and on_ray.to_dict() == plain.to_dict()
    assert fingerprint(on_ray.to_dict()) == fingerprint(plain.to_dict())


@pytest.mark.parametrize("argv", [
    ["ingest", "RAW", "--out", "S", "--executor", "ray"],
    ["ingest", "RAW", "--out", "S", "--set", "executor.kind=ray"],  # the pipeline's section asks for Ray
    ["ingest", "--from", "rlds", "R", "--out", "S", "--executor", "ray"],
    ["publish", "S", "--out", "D", "-p", "language_table_real", "--executor", "ray"],
    ["collect", "--sim", "--out", "O", "--executor", "ray"],
    ["collect", "--sim", "--policy", "oracle", "--out", "O", "--executor", "ray"],
    ["eval", "--policy", "random", "--executor", "ray"],
])
def test_executor_ray_without_ray_is_one_line_naming_the_extra(monkeypatch, argv):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now fails as if it were not installed
    result = runner.invoke(app, argv)
    assert result.exit_code == 2, result.output
    assert 'needs ray' in result.output and 'install it with pip install ".[ray]"' in result.output
    assert result.output.count("error:") == 1 and "Traceback" not in result.output


def test_the_executor_flag_overrides_the_pipelines_section(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)
    argv = ["ingest", str(tmp_path / "nope"), "--out", str(tmp_path / "s"), "--set", "executor.kind=ray"]
    result = runner.invoke(app, [*argv, "--executor", "local"])
    assert result.exit_code == 3 and "raw directory not found" in result.output, result.output
