"""The LeRobot v3 window loader: alignment, padding, normalization, split, cache, determinism, errors.

Datasets are written by stock lerobot's own writer (ltdata.policy.toy_dataset) at 45x80.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ltdata.errors import LtdataError
from ltdata.policy.loader import (
    ActionStats,
    LeRobotDatasetInfo,
    LoaderConfig,
    WindowStream,
    decode_episode,
    make_loader,
    window_indices,
)
from ltdata.policy.toy_dataset import ToySpec, write_toy_dataset

SIZE = (45, 80)


@pytest.fixture(scope="module")
def toy_dataset(tmp_path_factory) -> Path:
    """4 episodes of 8-12 steps (about 40 samples), 45x80, 5 Hz."""
    return write_toy_dataset(tmp_path_factory.mktemp("toy") / "ds", ToySpec(episodes=4, min_steps=8, max_steps=12))


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(src, dst)
    return dst


def _items(stream: WindowStream, workers: int = 0, batch: int = 8) -> list[dict]:
    out = []
    for b in make_loader(stream, batch, workers):
        for i in range(len(b["action"])):
            out.append({k: v[i] for k, v in b.items()})
    return out


def test_window_indices_pad_with_the_first_frame():
    assert window_indices(0, 4) == [0, 0, 0, 0]
    assert window_indices(1, 4) == [0, 0, 0, 1]
    assert window_indices(2, 4) == [0, 0, 1, 2]
    assert window_indices(3, 4) == [0, 1, 2, 3]
    assert window_indices(7, 4) == [4, 5, 6, 7]


def test_items_match_hand_computed_frames_actions_and_tasks(toy_dataset):
    ds = LeRobotDatasetInfo(toy_dataset)
    cfg = LoaderConfig(augment=False, num_workers=0)
    stream = WindowStream(ds, ds.episodes, cfg, False, SIZE, 4)
    items = _items(stream)
    assert len(items) == len(stream) == sum(e.length for e in ds.episodes)
    data = pd.read_parquet(toy_dataset / "data")
    tasks = pd.read_parquet(toy_dataset / "meta" / "tasks.parquet")
    stats = json.loads((toy_dataset / "meta" / "stats.json").read_text())["action"]
    decoded = {e.index: decode_episode(ds, e, *SIZE) for e in ds.episodes}
    for it in items:
        ep, step = int(it["episode"]), int(it["step"])
        row = data[(data.episode_index == ep) & (data.frame_index == step)].iloc[0]
        want_frames = decoded[ep][[max(step - 3, 0), max(step - 2, 0), max(step - 1, 0), step]]
        np.testing.assert_array_equal(it["frames"].permute(0, 2, 3, 1).numpy(), want_frames)
        want_action = (np.asarray(row["action"]) - np.asarray(stats["mean"])) / np.asarray(stats["std"])
        np.testing.assert_allclose(it["action"].numpy(), want_action, rtol=1e-5, atol=1e-5)
        assert ds.tasks[int(it["task"])] == tasks.index[tasks.task_index == row["task_index"]][0]


def test_decoded_frames_match_stock_lerobot(toy_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDatasetInfo(toy_dataset)
    stock = LeRobotDataset("ltdata/toy", root=toy_dataset, video_backend="torchcodec")
    ep = ds.episodes[2]
    ours = decode_episode(ds, ep, *SIZE)
    for k in (0, ep.length // 2, ep.length - 1):
        theirs = (stock[ep.from_index + k][ds.camera_key].permute(1, 2, 0).numpy() * 255).round()
        assert np.abs(ours[k].astype(float) - theirs).mean() < 2.0


def test_normalization_round_trip_and_dataset_stats(toy_dataset):
    ds = LeRobotDatasetInfo(toy_dataset)
    a = ds.actions
    back = ds.stats.denormalize(ds.stats.normalize(a))
    np.testing.assert_allclose(back, a, atol=1e-6)
    z = ds.stats.normalize(a)
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(z.std(0), 1, atol=1e-3)
    flat = ActionStats((0.5, -1.0), (0.0, 2.0))  # a constant axis must not blow up
    assert np.all(np.isfinite(flat.normalize(np.array([0.5, 1.0]))))


def test_fallback_split_holds_out_the_last_episodes(toy_dataset):
    ds = LeRobotDatasetInfo(toy_dataset)
    train, val = ds.split(0.05)
    assert [e.index for e in train] == [0, 1, 2] and [e.index for e in val] == [3]
    train, val = ds.split(0.5)
    assert [e.index for e in val] == [2, 3]


def test_recorded_split_is_used(toy_dataset, tmp_path):
    root = _copy(toy_dataset, tmp_path)
    info = json.loads((root / "meta" / "info.json").read_text())
    info["splits"] = {"train": "1:4", "validation": "0:1"}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    train, val = LeRobotDatasetInfo(root).split(0.05)
    assert [e.index for e in train] == [1, 2, 3] and [e.index for e in val] == [0]


def test_shuffled_stream_is_deterministic_and_complete(toy_dataset):
    ds = LeRobotDatasetInfo(toy_dataset)
    cfg = LoaderConfig(shuffle_buffer=16, seed=3)

    def keys(stream: WindowStream, workers: int) -> list[tuple[int, int]]:
        return [(int(i["episode"]), int(i["step"])) for i in _items(stream, workers, batch=1)]

    s = WindowStream(ds, ds.episodes, cfg, True, SIZE, 4)
    a, b = _items(s, 2), _items(s, 2)
    assert [(int(i["episode"]), int(i["step"])) for i in a] == [(int(i["episode"]), int(i["step"])) for i in b]
    for x, y in zip(a, b):  # augmentation is seeded too
        assert np.array_equal(x["frames"].numpy(), y["frames"].numpy())
    order = keys(s, 2)
    assert sorted(order) == sorted((e.index, k) for e in ds.episodes for k in range(e.length))
    assert order != sorted(order)  # mixed across episodes and steps
    s.set_epoch(1)
    assert keys(s, 2) != order
    other = WindowStream(ds, ds.episodes, LoaderConfig(shuffle_buffer=16, seed=4), True, SIZE, 4)
    assert keys(other, 2) != order


def test_augmentation_is_shared_by_the_window(toy_dataset):
    ds = LeRobotDatasetInfo(toy_dataset)
    plain = WindowStream(ds, ds.episodes, LoaderConfig(augment=False), False, SIZE, 4)
    aug = WindowStream(ds, ds.episodes, LoaderConfig(augment=True, shuffle_buffer=1), True, SIZE, 4)
    first = next(i for i in _items(aug) if int(i["step"]) == 0)  # window = one frame repeated 4 times
    f = first["frames"]
    assert f.shape == (4, 3, *SIZE)
    for t in range(1, 4):
        assert np.array_equal(f[0].numpy(), f[t].numpy())
    ref = next(i for i in _items(plain) if int(i["episode"]) == int(first["episode"]) and int(i["step"]) == 0)
    assert not np.array_equal(ref["frames"].numpy(), f.numpy())


def test_frame_cache_round_trip(toy_dataset, tmp_path):
    ds = LeRobotDatasetInfo(toy_dataset)
    cfg = LoaderConfig(augment=False, cache_dir=str(tmp_path / "cache"))
    stream = WindowStream(ds, ds.episodes, cfg, False, SIZE, 4)
    first = _items(stream)
    files = sorted((tmp_path / "cache").rglob("*.npy"))
    assert len(files) == len(ds.episodes)
    second = _items(stream)
    for x, y in zip(first, second):
        assert np.array_equal(x["frames"].numpy(), y["frames"].numpy())
    np.testing.assert_array_equal(np.load(files[0]), decode_episode(ds, ds.episodes[0], *SIZE))


def test_resizes_to_the_policy_image_size(toy_dataset):
    ds = LeRobotDatasetInfo(toy_dataset)
    frames = decode_episode(ds, ds.episodes[0], 24, 40)
    assert frames.shape == (ds.episodes[0].length, 24, 40, 3)


def test_a_running_policy_resizes_camera_frames_exactly_as_the_loader_resized_training_frames(toy_dataset):
    # The loader's frames at the model's size must be what LavaPolicy makes of the camera frame at the
    # dataset's size: one resize function for both (FFmpeg's scaler in the loader and torch's in the policy
    # gave other pixels)
    from ltdata.policy.checkpoint import model_input

    ds = LeRobotDatasetInfo(toy_dataset)
    ep = ds.episodes[1]
    native = decode_episode(ds, ep, *ds.video_size)
    small = decode_episode(ds, ep, 24, 40)
    for k in range(ep.length):
        np.testing.assert_array_equal(model_input(native[k], (24, 40)).permute(1, 2, 0).numpy(), small[k])
    floats = model_input(native[0].astype(np.float32) / 255.0, (24, 40))  # [0, 1] floats: the same frame
    np.testing.assert_array_equal(floats.permute(1, 2, 0).numpy(), small[0])


def test_missing_action_feature_is_a_clear_error(toy_dataset, tmp_path):
    root = _copy(toy_dataset, tmp_path)
    info = json.loads((root / "meta" / "info.json").read_text())
    del info["features"]["action"]
    (root / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(LtdataError, match=r"info\.json: no 'action' feature"):
        LeRobotDatasetInfo(root)


def test_missing_camera_is_a_clear_error(toy_dataset):
    with pytest.raises(LtdataError, match="no camera feature 'observation.images.wrist'"):
        LeRobotDatasetInfo(toy_dataset, camera="wrist")


def test_missing_stats_is_a_clear_error(toy_dataset, tmp_path):
    root = _copy(toy_dataset, tmp_path)
    (root / "meta" / "stats.json").unlink()
    with pytest.raises(LtdataError, match=r"stats\.json: missing"):
        LeRobotDatasetInfo(root)
    (root / "meta" / "stats.json").write_text(json.dumps({"observation.state": {"mean": [0, 0], "std": [1, 1]}}))
    with pytest.raises(LtdataError, match="no mean/std for 'action'"):
        LeRobotDatasetInfo(root)


def test_not_a_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(LtdataError, match="not a LeRobot v3.0 dataset"):
        LeRobotDatasetInfo(tmp_path)
