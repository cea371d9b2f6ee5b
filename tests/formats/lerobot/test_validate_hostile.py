"""validate and merge on corrupted LeRobot datasets: a good dataset from `ltdata publish`, one thing broken,
the violation named, never a traceback; where stock LeRobotDataset chokes on it, it really does."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.formats import lerobot as lerobot_fmt
from ltdata.store import hash_file
from tests.stages.publish.test_publish_lerobot_interop import store  # noqa: F401

os.environ["HF_HUB_OFFLINE"] = "1"
DATA0 = lerobot_fmt.DATA_PATH.format(chunk_index=0, file_index=0)
EPISODES0 = lerobot_fmt.EPISODES_PATH.format(chunk_index=0, file_index=0)


@pytest.fixture(scope="module")
def good(store, tmp_path_factory) -> Path:  # noqa: F811
    out = tmp_path_factory.mktemp("good") / "ds"
    result = CliRunner().invoke(app, ["publish", str(store.root), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert lerobot_fmt.validate(out) == []
    return out


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hash_file(p) for p in sorted(root.rglob("*")) if p.is_file()}


def _edit_info(root: Path, **changes) -> None:
    path = root / lerobot_fmt.INFO_PATH
    info = json.loads(path.read_text())
    for key, value in changes.items():
        if value is _DROP:
            info.pop(key)
        else:
            info[key] = value
    path.write_text(json.dumps(info))


def _feature_shape(root: Path) -> None:
    path = root / lerobot_fmt.INFO_PATH
    info = json.loads(path.read_text())
    info["features"]["action"]["shape"] = "two"
    path.write_text(json.dumps(info))


_DROP = object()


def _set_vector(root: Path, key: str, row: int, dim: int, value: float) -> None:
    path = root / DATA0
    t = pq.read_table(path)
    v = np.stack(t.column(key).to_numpy(zero_copy_only=False)).astype(np.float32)
    v[row, dim] = value
    arr = pa.FixedSizeListArray.from_arrays(pa.array(v.ravel(), pa.float32()), v.shape[1])
    pq.write_table(t.set_column(t.schema.get_field_index(key), t.schema.field(key), arr), path)


def _three_dim_action(root: Path) -> None:
    path = root / DATA0
    t = pq.read_table(path)
    a = np.stack(t.column("action").to_numpy(zero_copy_only=False)).astype(np.float32)
    a3 = np.concatenate([a, a[:, :1]], 1)
    pq.write_table(t.set_column(t.schema.get_field_index("action"), "action",
                                pa.FixedSizeListArray.from_arrays(pa.array(a3.ravel()), 3)), path)


def _stats(root: Path, key: str, stat: str, value) -> None:
    path = root / lerobot_fmt.STATS_PATH
    stats = json.loads(path.read_text())
    stats[key][stat][0] = value
    path.write_text(json.dumps(stats))  # json writes NaN / Infinity literals, as the bug did


def _drop_episode_column(root: Path) -> None:
    t = pq.read_table(root / EPISODES0)
    pq.write_table(t.drop_columns(["dataset_from_index"]), root / EPISODES0)


def _garble(rel: str):
    def garble(root: Path) -> None:
        path = root / rel if not rel.startswith("videos") else next((root / "videos").rglob("*.mp4"))
        path.write_bytes(path.read_bytes()[: 64] + b"\0garbage" * 50)
    return garble


# name: (corrupt, check, words in the message, stock LeRobotDataset fails on it)
CORRUPTIONS = {
    "nan_in_data": (lambda r: _set_vector(r, "action", 3, 0, np.nan), "values", "NaN or inf", False),
    "inf_in_data": (lambda r: _set_vector(r, "observation.state", 0, 1, np.inf), "values", "NaN or inf", False),
    "three_dim_action": (_three_dim_action, "shape", "action: 3 values per frame, info.json shape [2]", True),
    "nan_stats": (lambda r: _stats(r, "action", "mean", float("nan")), "stats", "NaN or inf", False),
    "inf_stats": (lambda r: _stats(r, "observation.state", "std", float("inf")), "stats", "NaN or inf", False),
    "missing_video": (lambda r: next((r / "videos").rglob("*.mp4")).unlink(), "video", "missing", True),
    "garbled_video": (_garble("videos"), "video", "unreadable", None),
    "missing_data_file": (lambda r: (r / DATA0).unlink(), "layout", "no data/chunk-*/file-*.parquet", True),
    "garbled_data_file": (_garble(DATA0), "layout", "unreadable parquet", True),
    "garbled_episodes_file": (_garble(EPISODES0), "layout", "unreadable parquet", None),
    "garbled_tasks": (_garble(lerobot_fmt.TASKS_PATH), "layout", "unreadable", None),
    "info_not_json": (lambda r: (r / lerobot_fmt.INFO_PATH).write_text("{'fps': 5"), "info", "unreadable JSON", None),
    "info_a_list": (lambda r: (r / lerobot_fmt.INFO_PATH).write_text("[5]"), "info", "not an object", None),
    "feature_shape_not_a_list": (_feature_shape, "features", "shape 'two'", None),
    "fps_a_string": (lambda r: _edit_info(r, fps="5"), "info", "fps is '5'; must be an integer >= 1", None),
    "episodes_without_a_column": (_drop_episode_column, "episodes", "dataset_from_index", None),
}
STOCK_NEEDS = {"codebase_version", "total_episodes", "total_frames", "features", "video_path"}  # measured: KeyError
for _key in lerobot_fmt.INFO_KEYS:
    CORRUPTIONS[f"info_without_{_key}"] = (lambda r, k=_key: _edit_info(r, **{k: _DROP}), "info",
                                           f"required key {_key!r} missing", True if _key in STOCK_NEEDS else None)


def _stock_fails(root: Path) -> bool:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    try:
        ds = LeRobotDataset("local/corrupt", root=root, video_backend="torchcodec")
        _ = [ds[i] for i in (0, len(ds) - 1)]
    except Exception:  # noqa: BLE001 - any failure counts: what matters is that validate caught it first
        return True
    return False


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_validate_and_merge_report_each_corruption(good, tmp_path, name):
    corrupt, check, words, stock = CORRUPTIONS[name]
    good_hashes = _hashes(good)
    bad = tmp_path / "bad"
    shutil.copytree(good, bad)
    corrupt(bad)
    bad_hashes = _hashes(bad)
    problems = lerobot_fmt.validate(bad)
    hits = [p for p in problems if p.check == check and words in p.message]
    assert hits, problems
    assert not [p for p in problems if p.check == "unchecked"], problems  # named, not caught by the last resort

    result = CliRunner().invoke(app, ["validate", str(bad)])
    assert result.exit_code == 1 and "Traceback" not in result.output and words in result.output, result.output
    merged = tmp_path / "merged"
    result = CliRunner().invoke(app, ["merge", str(good), str(bad), "--out", str(merged)])
    assert result.exit_code == 3, result.output
    assert "cannot merge" in result.output and "Traceback" not in result.output
    assert not merged.exists() and not list(tmp_path.glob(".merged*"))
    assert _hashes(bad) == bad_hashes and _hashes(good) == good_hashes  # validate and merge never write inputs
    if stock is not None:
        assert _stock_fails(bad) is stock, f"stock LeRobotDataset {'loads' if stock else 'fails on'} {name}"


def test_good_dataset_loads_in_stock_lerobot_and_merges(good, tmp_path):
    assert not _stock_fails(good)
    result = CliRunner().invoke(app, ["merge", str(good), str(good), "--out", str(tmp_path / "twice")])
    assert result.exit_code == 0, result.output
    assert lerobot_fmt.validate(tmp_path / "twice") == []
    total = lerobot_fmt.read_info(good)["total_episodes"]
    assert lerobot_fmt.read_info(tmp_path / "twice")["total_episodes"] == 2 * total


def test_validate_never_raises_on_any_broken_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    for root in (tmp_path / "empty", tmp_path / "missing"):
        problems = lerobot_fmt.validate(root)
        assert [p.check for p in problems] == ["layout"]
    weird = tmp_path / "weird"
    (weird / "meta").mkdir(parents=True)
    info = {**{k: None for k in lerobot_fmt.INFO_KEYS}, "features": {"a": 5}}
    (weird / lerobot_fmt.INFO_PATH).write_text(json.dumps(info))
    problems = lerobot_fmt.validate(weird)
    assert {p.check for p in problems} <= {"info", "features"} and len(problems) >= 10
