"""Exit codes by class (0 ok, 1 failure / --strict / crash / validate, 2 usage, 3 input rejected), a missing extra
named with its pip line, and quiet third-party imports."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.extras import MissingExtraError, quiet_tensorflow, require_extra

runner = CliRunner()


def _one_error_line(output: str) -> bool:
    return output.count("error:") == 1 and "Traceback" not in output


def _uninstall(monkeypatch, module: str) -> None:
    """Make `module`'s package look not installed for one test: the package and every submodule an earlier
    test imported (`import a.b` finds a cached `a.b` even when `a` is None in sys.modules)."""
    top = module.split(".")[0]
    for name in [top, *(n for n in list(sys.modules) if n.startswith(top + "."))]:
        monkeypatch.setitem(sys.modules, name, None)


@pytest.fixture(scope="module")
def store(raw_corpus, tmp_path_factory) -> Path:
    """The synthetic corpus ingested at 2 Hz (few steps: cheap)."""
    raw, _ = raw_corpus
    out = tmp_path_factory.mktemp("errors") / "store"
    result = runner.invoke(app, ["ingest", str(raw), "--out", str(out), "--no-qa", "--set", "camera.width=320",
                                 "--set", "camera.height=180", "--set", "sync.control_rate_hz=2"])
    assert result.exit_code == 0, result.output
    return out


# ---------------------------------------------------------------------------- usage: 2

@pytest.mark.parametrize("argv", [
    ["ingest", "RAW", "--out", "S", "--from", "nope"],
    ["ingest", "RAW", "--out", "S", "--camera-latency", "80ms"],
    ["publish", "STORE", "--out", "D", "-p", "language_table_real", "--set", "publish.crf=99"],
    ["train", "--dataset", "D", "--image-size", "80"],
    ["collect", "--out", "O"],
    ["eval", "--policy", "/no/such/checkpoint"],
])
def test_usage_errors_exit_2(argv):
    result = runner.invoke(app, argv)
    assert result.exit_code == 2 and _one_error_line(result.output), result.output


def test_camera_latency_80ms_says_to_write_seconds_or_auto():
    result = runner.invoke(app, ["ingest", "RAW", "--out", "S", "--camera-latency", "80ms"])
    assert "camera.latency (from --camera-latency): '80ms': write the latency in seconds (e.g. 0.08) or auto" \
        in result.output


# ---------------------------------------------------------------------------- input rejected: 3

@pytest.mark.parametrize("argv", [
    ["ingest", "{tmp}/no_raw", "--out", "{tmp}/s"],
    ["relabel-join", "{tmp}/no_store", "{tmp}/l.csv"],
    ["publish", "{tmp}/no_store", "--out", "{tmp}/ds"],
    ["stats", "{tmp}/no_store"],
    ["train", "--dataset", "{tmp}", "--out", "{tmp}/run"],
    ["merge", "{tmp}", "{tmp}", "--out", "{tmp}/m"],
])
def test_missing_or_malformed_input_exits_3(argv, tmp_path):
    result = runner.invoke(app, [a.format(tmp=tmp_path) for a in argv])
    assert result.exit_code == 3 and _one_error_line(result.output), result.output


def test_a_join_whose_only_label_file_is_missing_exits_3(store, tmp_path):
    missing = tmp_path / "typo.csv"
    result = runner.invoke(app, ["relabel-join", str(store), str(missing)])
    assert result.exit_code == 3, result.output
    assert f"no label file could be read: {missing.resolve()} not found" in result.output
    result = runner.invoke(app, ["relabel-join", str(store), str(missing), "--json"])
    assert result.exit_code == 3, result.output


def test_publish_of_a_store_with_nothing_to_publish_exits_3(store, tmp_path):
    result = runner.invoke(app, ["publish", str(store), "--out", str(tmp_path / "ds")])
    assert result.exit_code == 3 and _one_error_line(result.output), result.output


# ---------------------------------------------------------------------------- failure: 1

def test_strict_meeting_a_reject_exits_1(store, tmp_path):
    labels = tmp_path / "l.csv"
    labels.write_text("episode_id,start,end,unit,instruction\nno_such_episode,0,1,s,push the block\n")
    result = runner.invoke(app, ["relabel-join", str(store), str(labels), "--strict"])
    assert result.exit_code == 1 and "--strict" in result.output and _one_error_line(result.output), result.output


def test_an_unwritable_output_exits_1(raw_corpus, tmp_path):
    raw, _ = raw_corpus
    (tmp_path / "file").write_text("x")
    result = runner.invoke(app, ["ingest", str(raw), "--out", str(tmp_path / "file"), "--no-qa"])
    assert result.exit_code == 1 and _one_error_line(result.output), result.output


def test_a_crash_exits_1_with_its_traceback(monkeypatch, tmp_path):
    def bug(*args, **kwargs):
        raise RuntimeError("a bug in ltdata")

    monkeypatch.setattr("ltdata_cli.ingest.ingest", bug)
    result = runner.invoke(app, ["ingest", str(tmp_path), "--out", str(tmp_path / "s")])
    assert result.exit_code == 1 and isinstance(result.exception, RuntimeError)


def test_validate_failures_exit_1_with_their_own_summary_line(tmp_path):
    result = runner.invoke(app, ["validate", str(tmp_path)])
    assert result.exit_code == 1 and "error:" not in result.output
    assert result.output.splitlines()[-1] == f"invalid: {tmp_path} fails 1 check(s) (layout)"


# ---------------------------------------------------------------------------- missing extras: 2 + the pip line

@pytest.mark.parametrize("module,argv,extra", [
    ("torch", ["train", "--dataset", "D"], "train"),
    ("torch", ["eval", "--policy", "runs/x/checkpoints/last"], "train"),
    ("torch", ["run", "--policy", "CKPT", "--robot", "sim"], "train"),
    ("pybullet", ["eval", "--policy", "random"], "sim"),
    ("pybullet", ["collect", "--sim", "--out", "O"], "sim"),
    ("pybullet", ["run", "--policy", "random", "--robot", "a=sim"], "sim"),
    ("tensorflow_datasets", ["publish", "S", "--out", "D", "--format", "rlds"], "rlds"),
    ("tensorflow_datasets", ["ingest", "--from", "rlds", "R", "--out", "S"], "rlds"),
])
def test_a_missing_extra_names_its_pip_line(monkeypatch, module, argv, extra):
    _uninstall(monkeypatch, module)  # `import module` now fails as if it were not installed
    result = runner.invoke(app, argv)
    assert result.exit_code == 2, result.output
    assert f'install it with pip install ".[{extra}]"' in result.output and f"needs {module}" in result.output
    assert _one_error_line(result.output)


@pytest.mark.parametrize("module,extra", [("lerobot.datasets.lerobot_dataset", "lerobot"), ("mcap", "mcap"),
                                          ("xarm.wrapper", "robot"), ("torch", "train")])
def test_library_entry_points_raise_a_missing_extra_error(monkeypatch, module, extra):
    _uninstall(monkeypatch, module)
    with pytest.raises(MissingExtraError, match=rf'pip install "\.\[{extra}\]"') as info:
        require_extra(module, extra, "this")
    assert isinstance(info.value, ImportError)  # code that probes with `except ImportError` still works


def test_the_xarm_robot_says_how_to_install_its_sdk(monkeypatch):
    from ltdata.robot.xarm import _sdk_factory

    with contextlib.suppress(ImportError):
        import xarm.wrapper  # noqa: F401  (cached, as a robot test run earlier leaves it: order must not matter)
    _uninstall(monkeypatch, "xarm.wrapper")
    with pytest.raises(MissingExtraError, match=r'--robot xarm:IP: needs xarm.*pip install "\.\[robot\]"'):
        _sdk_factory("192.0.2.1")


# ---------------------------------------------------------------------------- quiet third parties

def test_the_simulator_imports_pybullet_without_its_build_banner():
    pytest.importorskip("pybullet")
    proc = subprocess.run([sys.executable, "-c", "import ltdata.sim.env"], capture_output=True, text=True,
                          timeout=25, cwd=Path(__file__).resolve().parents[2])
    assert proc.returncode == 0, proc.stderr
    assert "pybullet build time" not in proc.stdout + proc.stderr


def test_tensorflow_logs_are_quiet_unless_the_user_chose(monkeypatch):
    import logging

    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "")  # recorded first, so what quiet_tensorflow sets is undone after
    monkeypatch.delenv("TF_CPP_MIN_LOG_LEVEL")
    for name in ("absl", "tensorflow"):
        monkeypatch.setattr(logging.getLogger(name), "level", logging.NOTSET)
    quiet_tensorflow()
    assert os.environ["TF_CPP_MIN_LOG_LEVEL"] == "2" and logging.getLogger("absl").level == logging.WARNING
    monkeypatch.setenv("TF_CPP_MIN_LOG_LEVEL", "0")
    monkeypatch.setattr(logging.getLogger("absl"), "level", logging.DEBUG)
    quiet_tensorflow()
    assert os.environ["TF_CPP_MIN_LOG_LEVEL"] == "0" and logging.getLogger("absl").level == logging.DEBUG


# ---------------------------------------------------------------------------- conventions: stdout, no wrapped errors

def test_version_and_pipelines_print_to_stdout():
    from ltdata import __version__

    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.stdout == f"ltdata {__version__}\n" and result.stderr == ""
    result = runner.invoke(app, ["pipelines"])
    assert result.exit_code == 0 and result.stderr == "", result.output
    assert {line.split()[0] for line in result.stdout.splitlines()} >= {"language_table_real", "language_table_sim"}


@pytest.mark.parametrize("columns", ["40", "200"])
def test_an_error_longer_than_the_terminal_is_one_unbroken_line(tmp_path, columns):
    """A real process at the width a user has: Rich reads COLUMNS when it starts (CliRunner cannot show this)."""
    store = tmp_path / ("a_store_path_long_enough_to_pass_any_terminal_width_" * 2) / "store"
    env = {**os.environ, "COLUMNS": columns, "TERM": "xterm-256color"}
    proc = subprocess.run([sys.executable, "-m", "ltdata_cli.main", "stats", str(store)], capture_output=True,
                          text=True, timeout=25, env=env, cwd=tmp_path)
    assert proc.returncode == 3, proc.stderr
    (line,) = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert line.startswith("error: ") and str(store) in line and len(line) > 120, proc.stderr
