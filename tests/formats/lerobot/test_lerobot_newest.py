"""Interop with the newest stock LeRobot (Python 3.12, its own venv made by scripts/install.sh):
it loads what ltdata publishes, and ltdata loads and validates what it writes."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import ltdata
from ltdata.formats import lerobot as lerobot_fmt
from ltdata.stages.ingest import ingest
from ltdata.stages.publish import publish
from tests.support.pipelines import small_pipeline

REPO = Path(__file__).resolve().parents[3]
VENV_PYTHON = REPO / ".venv-lerobot-newest" / "bin" / "python"
SCRIPT = Path(__file__).resolve().parents[2] / "interop" / "lerobot_stock.py"


def _stock_python() -> Path:
    if VENV_PYTHON.exists():
        return VENV_PYTHON
    if shutil.which("python3.12") is None and not list(Path.home().glob(".pyenv/versions/3.12*/bin/python3.12")):
        pytest.skip("no Python 3.12 on this machine for the newest LeRobot")
    pytest.fail(f"{VENV_PYTHON} is missing: run scripts/install.sh (it builds the newest-LeRobot venv)")


def _stock(*args: str) -> dict:
    proc = subprocess.run([str(_stock_python()), str(SCRIPT), *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_newest_stock_lerobot_loads_an_ltdata_dataset(raw_corpus, tmp_path):
    raw, _ = raw_corpus
    ingest(raw, tmp_path / "store", small_pipeline(), qa_plots=False)
    out = tmp_path / "ds"
    publish(tmp_path / "store", out, small_pipeline(**{"publish.layout": "collect"}))
    data = lerobot_fmt.read_data(out).sort_by("index")
    expected = tmp_path / "expected.npz"
    np.savez(expected, action=np.stack(data.column("action").to_numpy(zero_copy_only=False)).astype(np.float32),
             state=np.stack(data.column("observation.state").to_numpy(zero_copy_only=False)).astype(np.float32),
             camera_key=np.array("observation.images.main"))
    got = _stock("read", str(out), str(expected))
    info = lerobot_fmt.read_info(out)
    assert got["frames"] == info["total_frames"] == data.num_rows
    assert got["episodes"] == info["total_episodes"] and got["fps"] == info["fps"]
    assert got["frame_shape"] == [3, 180, 320] and 0.0 < got["frame_mean"] < 1.0
    assert got["tasks"] == ["play"]


def test_ltdata_loads_and_validates_what_newest_stock_lerobot_writes(tmp_path):
    out = tmp_path / "stock"
    got = _stock("write", str(out))
    assert got["lerobot"].split(".")[:2] >= ["0", "6"]
    assert lerobot_fmt.validate(out, decode=True) == []
    ds = ltdata.load(out)
    assert ds.fps == 10 and ds.lengths == [6, 6] and ds.cameras == ["cam"]
    ep = ds[1]
    assert ep.instruction == "stock task 1"
    np.testing.assert_allclose(ep.columns["action"][:, 0], 0.01 * np.arange(6), rtol=1e-6)
    frames = ep.frames().all()
    assert frames.shape == (6, 48, 64, 3)
    bright = (frames[:, 24, :, 0] > 100).sum(axis=1)  # the bar grows 8 px per frame
    assert np.all(np.abs(bright - 8 * np.arange(1, 7)) <= 2), bright
