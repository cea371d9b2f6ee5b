"""`ltdata stats` numbers (paper ratio vs. union coverage), per-annotator counts, PNG and the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pytest
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.labels.synthetic import write_labels
from ltdata.stats import compute_stats, union_steps
from ltdata.store import Store


def test_union_counts_each_step_once():
    seg = pa.table({"episode_id": ["a", "a", "a", "b", "a"], "run": [0, 0, 0, 0, 1],
                    "first_step": [0, 5, 20, 0, 0], "last_step": [9, 14, 20, 3, 1]})
    assert union_steps(seg) == 15 + 1 + 4 + 2


def test_stats_cli_json_and_png(base_store, tmp_path):
    store_dir = tmp_path / "store"
    shutil.copytree(base_store, store_dir)
    labels = write_labels(tmp_path / "l.csv", pa.table({
        "episode_id": ["ep0000", "ep0000", "ep0001", "ep0002"],
        "start_s": [1.0, 2.0, 1.0, 1.0], "end_s": [5.0, 4.0, 3.0, 3.0],
        "instruction": ["push the red star up", "push the red star", "push the red star", "x"],
        "annotator": ["ann", "ann", "bob", None]}))
    runner = CliRunner()
    res = runner.invoke(app, ["relabel-join", str(store_dir), str(labels), "--json"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["stats", str(store_dir), "--json"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    store = Store.open(store_dir)
    seg = store.segments()
    eps = store.episodes()
    assert data["episodes"] == eps.num_rows == 3
    assert data["demonstrations"] == seg.num_rows
    assert data["unique_instructions"] == 3
    collect_h = sum(eps.column("duration_s").to_pylist()) / 3600
    demo_h = sum(seg.column("n_steps").to_pylist()) * 0.2 / 3600
    assert data["collect_hours"] == pytest.approx(collect_h)
    assert data["demo_over_collect"] == pytest.approx(demo_h / collect_h)
    assert data["union_over_collect"] < data["demo_over_collect"]  # the overlap on ep0000 counts once
    assert data["annotators"] == 2 and data["per_annotator"]["(none)"] >= 1
    assert Path(data["png"]).stat().st_size > 5000
    res = runner.invoke(app, ["stats", str(store_dir)])
    assert res.exit_code == 0 and "instruction hours / collect hours" in res.stdout
    assert compute_stats(store).demonstrations == seg.num_rows


def test_cli_errors_are_one_line(base_store, tmp_path):
    res = CliRunner().invoke(app, ["relabel-join", str(tmp_path / "nostore"), str(tmp_path / "x.csv")])
    assert res.exit_code == 3 and "not an ltdata store" in " ".join(res.output.split())
    store_dir = tmp_path / "store"
    shutil.copytree(base_store, store_dir)
    res = CliRunner().invoke(app, ["relabel-join", str(store_dir), str(tmp_path / "x.csv"), "--gap-policy", "merge"])
    assert res.exit_code == 2 and "gap_policy" in " ".join(res.output.split())
