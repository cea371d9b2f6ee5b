"""Published datasets load in stock LeRobot (torchcodec, offline) and match the store exactly."""

from __future__ import annotations

import io
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ltdata import schema
from ltdata.formats import lerobot as lerobot_fmt
from ltdata.frames import Resize, read_frames
from ltdata.stages.publish import publish
from ltdata.store import SEGMENT_SCHEMA, Store
from tests.support.pipelines import small_pipeline

os.environ["HF_HUB_OFFLINE"] = "1"


def write_segments(store: Store, spans: list[tuple[str, int, int, int, str]]) -> None:
    """segments.parquet from (episode, run, first_step, last_step, instruction) rows."""
    rows = [dict(segment_id=f"{e}-{r}-{a}-{b}-{i}", episode_id=e, run=r, first_step=a, last_step=b, n_steps=b - a + 1,
                 start_ns=0, end_ns=0, instruction_raw=t + "!", instruction=t, annotator="ann", label_id=f"l{i}",
                 source_file="labels.csv", source_row=i, count=1)
            for i, (e, r, a, b, t) in enumerate(spans)]
    pq.write_table(pa.Table.from_pylist(rows, schema=SEGMENT_SCHEMA), store.root / "segments.parquet")


def overlapping_spans(store: Store, per_run: int = 2, length: int = 8) -> list[tuple[str, int, int, int, str]]:
    """`per_run` overlapping segments per run (the second starts inside the first), two instructions."""
    spans = []
    for r in store.runs().to_pylist():
        n = r["n_steps"]
        for k in range(per_run):
            a = min(k * length // 2, max(0, n - 2))
            spans.append((r["episode_id"], r["run"], a, min(n - 1, a + length - 1),
                          ["push the red moon left", "slide the blue cube up"][k % 2]))
    return spans


@pytest.fixture(scope="module")
def store(base_store, tmp_path_factory) -> Store:
    """The shared ingested store (conftest's `base_store`), copied, with overlapping segments joined on."""
    root = tmp_path_factory.mktemp("pub") / "store"
    shutil.copytree(base_store, root)
    st = Store.open(root)
    write_segments(st, overlapping_spans(st))
    return st


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


def check_against_store(ds_root: Path, store: Store, width: int = 320, height: int = 180) -> None:
    """Every item of the stock LeRobotDataset equals the store (via the sidecar's provenance)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/test", root=ds_root, video_backend="torchcodec")
    side = lerobot_fmt.read_sidecar(ds_root).to_pylist()
    assert ds.num_episodes == len(side)
    items = [ds[i] for i in range(len(ds))]
    pos = 0
    for ep_index, row in enumerate(side):
        assert row["episode_index"] == ep_index
        steps = store.steps(row["source_episode_id"])
        run, step = steps.column("run").to_numpy(), steps.column("step").to_numpy()
        sel = np.flatnonzero((run == row["run"]) & (step >= row["first_step"]) & (step <= row["last_step"]))
        cam_key = schema.lerobot_image_key("main")
        fi = steps.column(schema.frame_index_col("main")).to_numpy()[sel]
        want_frames = read_frames(store.frame_source(row["source_episode_id"], "main"),
                                  store.frames(row["source_episode_id"], "main"), fi, Resize(width, height))
        for k, s in enumerate(sel):
            item = items[pos]
            assert item["episode_index"].item() == ep_index
            assert item["frame_index"].item() == k
            assert item["index"].item() == pos
            assert item["task"] == row["task"]
            assert abs(item["timestamp"].item() - k / ds.fps) < 1e-6
            for f in schema.VECTOR_FEATURES:
                want = np.asarray(steps.column(f.store)[int(s)].as_py(), np.float64).astype(np.float32)
                np.testing.assert_array_equal(item[f.lerobot].numpy(), want)
            got = (item[cam_key].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
            assert got.shape == (height, width, 3)
            assert psnr(got, want_frames[k]) >= 30.0, (ep_index, k, psnr(got, want_frames[k]))
            pos += 1
    assert pos == len(ds)


def test_segments_layout_loads_in_lerobot(store, tmp_path):
    out = tmp_path / "ds"
    report = publish(store.root, out, small_pipeline())
    spans = overlapping_spans(store)
    assert report.episodes == len(spans) and report.rejects == []
    assert lerobot_fmt.validate(out, decode=True) == []
    check_against_store(out, store)
    info = lerobot_fmt.read_info(out)
    assert info["fps"] == 5 and info["robot_type"] == "xarm6"
    assert info["features"]["observation.state"]["names"] == ["x", "y"]
    assert "observation.joint_1" in info["features"]  # extra robot column carried through
    tasks = lerobot_fmt.read_tasks(out)
    assert sorted(tasks.values()) == sorted({s[4] for s in spans})
    side = lerobot_fmt.read_sidecar(out).to_pylist()
    assert all(r["split"] in ("train", "validation") for r in side)
    # splits by collect episode: every store episode's segments share one split
    by_src: dict[str, set[str]] = {}
    for r in side:
        by_src.setdefault(r["source_episode_id"], set()).add(r["split"])
    assert all(len(v) == 1 for v in by_src.values())
    # stats: exact mean/std of the published float32 values, images per channel in [0, 1]
    stats = json.loads((out / lerobot_fmt.STATS_PATH).read_text())
    data = lerobot_fmt.read_data(out)
    state = np.stack(data.column("observation.state").to_numpy(zero_copy_only=False)).astype(np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-12)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(0), rtol=1e-12)
    img = np.asarray(stats[schema.lerobot_image_key("main")]["mean"])
    assert img.shape == (3, 1, 1) and np.all((img > 0) & (img < 1))
    # a second run with nothing changed is a no-op
    assert publish(store.root, out, small_pipeline()).up_to_date


def test_collect_layout_loads_in_lerobot(store, tmp_path):
    out = tmp_path / "ds"
    pipe = small_pipeline(**{"publish.layout": "collect", "publish.image_width": 160, "publish.image_height": 90})
    report = publish(store.root, out, pipe)
    assert report.episodes == store.runs().num_rows
    assert lerobot_fmt.read_tasks(out) == {0: schema.LEROBOT_COLLECT_TASK}
    assert lerobot_fmt.validate(out) == []
    check_against_store(out, store, 160, 90)
    side = lerobot_fmt.read_sidecar(out).to_pylist()
    labeled = [seg for r in side for seg in json.loads(r["provenance"])["segments"]]
    assert len(labeled) == len(overlapping_spans(store))


def test_rollover_many_files_still_loads(store, tmp_path):
    out = tmp_path / "ds"
    pipe = small_pipeline(**{"publish.data_files_size_in_mb": 0.0005, "publish.video_files_size_in_mb": 0.002,
                             "publish.chunks_size": 2})
    publish(store.root, out, pipe)
    data_files = list((out / "data").rglob("*.parquet"))
    video_files = list((out / "videos").rglob("*.mp4"))
    assert len(data_files) > 3 and len(video_files) > 3
    assert len(list((out / "data").iterdir())) > 1  # several chunks
    assert lerobot_fmt.validate(out) == []
    check_against_store(out, store)


def test_image_record_source_frames(tmp_path):
    """Encoded image records (imports) decode and resize like video frames."""
    from PIL import Image

    from ltdata.store import FRAME_SCHEMA, FrameSource

    rng = np.random.default_rng(0)
    imgs = [np.kron(rng.integers(0, 255, (18, 32, 3)), np.ones((10, 10, 1))).astype(np.uint8) for _ in range(4)]
    blobs = []
    for im in imgs:
        buf = io.BytesIO()
        Image.fromarray(im).save(buf, format="PNG")
        blobs.append(buf.getvalue())
    pq.write_table(pa.table({"image": pa.array(blobs, pa.binary())}), tmp_path / "images.parquet")
    n = len(imgs)
    table = pa.Table.from_arrays([pa.array(np.arange(n)), pa.nulls(n, pa.int64()), pa.array(np.zeros(n)),
                                  pa.array(np.arange(n)), pa.nulls(n, pa.int64()), pa.nulls(n, pa.int64()),
                                  pa.nulls(n, pa.int64()), pa.array(np.arange(n)[::-1].copy())], schema=FRAME_SCHEMA)
    src = FrameSource("image_records", str(tmp_path / "images.parquet"), encoding="png", width=320, height=180)
    got = read_frames(src, table, [0, 2, 2], Resize(32, 18))
    assert got.shape == (3, 18, 32, 3)
    np.testing.assert_array_equal(got[0], imgs[3][::10, ::10])  # record column reversed; blocks area-average exactly
    np.testing.assert_array_equal(got[1], imgs[1][::10, ::10])


def test_seeking_decode_equals_sequential(store):
    eid = store.episode_ids()[0]
    src, table = store.frame_source(eid, "main"), store.frames(eid, "main")
    want = [0, 1, 7, 90, 91, 200, table.num_rows - 1]
    from ltdata.frames import iter_frames

    seq = dict(iter_frames(src, table, want, seek_gap=10**9))
    seek = dict(iter_frames(src, table, want, seek_gap=2))
    assert sorted(seq) == want
    for k in want:
        np.testing.assert_array_equal(seq[k], seek[k])


def copy_store(store: Store, dst: Path) -> Store:
    shutil.copytree(store.root, dst)
    return Store.open(dst)
