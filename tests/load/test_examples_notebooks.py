"""The example notebooks run, top to bottom, on a small copy of the demo's output (nbclient, a real kernel)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory) -> Path:
    """What `ltdata demo` leaves (sim/raw, sim/labels, store, lerobot), from 12 simulated seconds."""
    from ltdata.config import load_pipeline
    from ltdata.sim.collect import LABELS_DIR, RAW_DIR, CollectConfig, collect
    from ltdata.stages.ingest import ingest
    from ltdata.stages.publish import publish
    from ltdata.stages.relabel_join import relabel_join

    out = tmp_path_factory.mktemp("demo_out")
    collect(out / "sim", CollectConfig(minutes=0.2, episode_minutes=0.1, seed=3, labels_per_episode=6))
    pipe = load_pipeline("language_table_sim")
    ingest(out / "sim" / RAW_DIR, out / "store", pipe, qa_plots=False)
    relabel_join(out / "store", sorted((out / "sim" / LABELS_DIR).glob("*.csv")), pipe)
    publish(out / "store", out / "lerobot", pipe)
    return out


def _run(name: str, demo_out: Path, tmp_path: Path, **env: str) -> nbformat.NotebookNode:
    book = nbformat.read(EXAMPLES / f"{name}.ipynb", as_version=4)
    old = dict(os.environ)
    os.environ.update({"LTDATA_DEMO_OUT": str(demo_out), **env})
    try:
        nbclient.NotebookClient(book, timeout=60, kernel_name="python3",
                                resources={"metadata": {"path": str(tmp_path)}}).execute()
    finally:
        os.environ.clear()
        os.environ.update(old)
    return book


def _outputs(book, kind: str) -> list:
    return [o for c in book.cells if c.cell_type == "code" for o in c.outputs if kind in o.get("data", {})]


def _cell_outputs(book, marker: str, kind: str) -> list:
    """The `kind` outputs of the one code cell whose source holds `marker`."""
    (cell,) = [c for c in book.cells if c.cell_type == "code" and marker in c.source]
    return [o for o in cell.outputs if kind in o.get("data", {})]


def test_01_load_and_look_shows_frames_actions_and_a_table(demo_out, tmp_path):
    book = _run("01_load_and_look", demo_out, tmp_path)
    assert len(_outputs(book, "image/png")) >= 2  # the frame grid and the action plot
    assert _cell_outputs(book, "frames.take(picks)", "image/png")  # the frame grid, drawn by its own cell
    assert _cell_outputs(book, 'ep.columns["action"]', "image/png")  # the action plot
    (table,) = _cell_outputs(book, "per_episode.head(", "text/html")  # the episode table (pandas)
    assert "<table" in table["data"]["text/html"] and "instruction" in table["data"]["text/html"]
    tables = [o["data"]["text/html"] for o in _outputs(book, "text/html")]
    assert any("<table" in t and "instruction" in t for t in tables)  # the episode table
    assert any("data:image/jpeg;base64" in t for t in tables)  # the dataset's thumbnails


def test_02_from_raw_to_dataset_runs_every_stage(demo_out, tmp_path):
    book = _run("02_from_raw_to_dataset", demo_out, tmp_path)
    assert len(_outputs(book, "image/png")) >= 1  # the sync QA picture
    assert any("latency_method" in o["data"]["text/html"] for o in _outputs(book, "text/html"))


def test_03_train_and_eval_shows_a_curve_and_success(demo_out, tmp_path):
    book = _run("03_train_and_eval", demo_out, tmp_path, LTDATA_NB_TRAIN_STEPS="4", LTDATA_NB_EVAL_EPISODES="1")
    assert len(_outputs(book, "image/png")) >= 1
    assert any("success" in o["data"]["text/html"] for o in _outputs(book, "text/html"))


def test_docs_notebooks_md_tells_what_the_demo_data_has(demo_out):
    """docs/notebooks.md's stated rate, camera and `print(ds)` line are the demo data's (they once said 5 Hz,
    'main')."""
    import re

    import ltdata

    doc = (EXAMPLES.parent / "docs" / "notebooks.md").read_text()
    stated = re.search(r"runs at (\d+) Hz with one camera, '(\w+)'", doc)
    example = re.search(r"print\(ds\) +# one line, e\.g\. (<ltdata .*>)", doc)
    assert stated and example, "docs/notebooks.md must state the demo's rate, camera and a `print(ds)` line"
    ds = ltdata.load(demo_out / "lerobot")
    assert (ds.fps, ds.cameras) == (float(stated.group(1)), [stated.group(2)])
    shown = example.group(1)
    pattern = re.escape(shown).replace("demo_out/lerobot", ".*").replace("N", r"\d+").replace("M", r"\d+")
    assert re.fullmatch(pattern.replace("K", r"\d+"), repr(ds)), (shown, repr(ds))
