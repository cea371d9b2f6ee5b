"""`ltdata.load` as a notebook user meets it: slices clamp, reprs stay short, HTML shows a table and
thumbnails, pandas and torch views agree with the episodes, and image-stored LeRobot cameras read."""

from __future__ import annotations

import numpy as np
import pytest

import ltdata
from ltdata.errors import LtdataError
from ltdata.stages.ingest import ingest
from ltdata.store import Store
from tests.support.pipelines import small_pipeline


@pytest.fixture(scope="module")
def store(raw_corpus, tmp_path_factory) -> Store:
    raw, _ = raw_corpus
    root = tmp_path_factory.mktemp("load") / "store"
    ingest(raw, root, small_pipeline(), qa_plots=False)
    return Store.open(root)


def test_slices_clamp_and_reprs_stay_short(store):
    ds = ltdata.load(store.root)
    ep = ds[0]
    frames = ep.frames()
    assert len(frames) == ep.length
    past = frames[ep.length + 2:ep.length + 6]  # a slice past the end is empty, as for a list
    assert past.shape == (0, 180, 320, 3) and past.dtype == np.uint8
    tail = frames[ep.length - 2:ep.length + 10]
    assert tail.shape == (2, 180, 320, 3)
    np.testing.assert_array_equal(tail[-1], frames[-1])
    with pytest.raises(IndexError, match="frames"):
        frames[ep.length]
    assert f"{ep.length} frames of 180x320x3" in repr(frames)
    for text in (repr(ds), repr(ep)):
        assert "\n" not in text and "array" not in text and len(text) < 300
    assert f"{ds.n_steps} steps" in repr(ds) and ds.n_steps == sum(ds.lengths)


def test_html_reprs_show_a_table_and_thumbnails(store):
    ds = ltdata.load(store.root)
    page = ds._repr_html_()
    assert page.count("<tr>") == min(len(ds), 20) + 1 and "data:image/jpeg;base64," in page
    ep_page = ds[0]._repr_html_()
    assert "<table>" in ep_page and ep_page.count("<img") == min(6, ds[0].length)
    assert "observation.state" in ep_page


def test_pandas_and_torch_views_match_the_episodes(store):
    ds = ltdata.load(store.root)
    df = ds.to_pandas()
    assert len(df) == ds.n_steps
    first = ds[0]
    np.testing.assert_array_equal(df["action[0]"].to_numpy()[:first.length], first.columns["action"][:, 0])
    assert set(df["episode_index"]) == set(range(len(ds)))
    steps = ds.torch()
    assert len(steps) == ds.n_steps
    item = steps[first.length + 1]  # second step of the second episode
    second = ds[1]
    np.testing.assert_allclose(item["observation.state"].numpy(), second.columns["observation.state"][1], rtol=1e-6)
    img = item["observation.images.main"]
    assert tuple(img.shape) == (3, 180, 320) and 0.0 <= float(img.min()) and float(img.max()) <= 1.0
    assert (item["episode_index"], item["frame_index"]) == (1, 1)
    with pytest.raises(LtdataError, match="no camera"):
        ds.torch("nope")


def test_image_stored_lerobot_camera_is_readable(tmp_path):
    """A dataset written by stock LeRobot with an `image` (not video) camera: frames decode from the bytes."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {"observation.images.cam": {"dtype": "image", "shape": (24, 32, 3),
                                        "names": ["height", "width", "channels"]},
             "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
             "action": {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]}}
    root = tmp_path / "img_ds"
    writer = LeRobotDataset.create("local/img", fps=5, root=root, features=feats, use_videos=False)
    for e in range(2):
        for k in range(4):
            writer.add_frame({"observation.images.cam": np.full((24, 32, 3), 40 * k + e, np.uint8),
                              "observation.state": np.array([k, e], np.float32),
                              "action": np.array([0.1, -0.1], np.float32), "task": f"task {e}"})
        writer.save_episode()
    writer.finalize()
    ds = ltdata.load(root)
    assert ds.cameras == ["cam"] and ds.lengths == [4, 4]
    frames = ds[1].frames()
    assert frames.shape == (24, 32, 3)
    assert frames[2].shape == (24, 32, 3) and int(frames[2][0, 0, 0]) == 81
    np.testing.assert_array_equal(ds[1].columns["observation.state"][:, 0], [0, 1, 2, 3])


def test_an_episode_without_a_camera_says_so(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    feats = {"action": {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]}}
    writer = LeRobotDataset.create("local/nocam", fps=5, root=tmp_path / "nocam", features=feats, use_videos=False)
    for _ in range(3):
        writer.add_frame({"action": np.zeros(2, np.float32), "task": "t"})
    writer.save_episode()
    writer.finalize()
    ep = ltdata.load(tmp_path / "nocam")[0]
    with pytest.raises(LtdataError, match="no camera"):
        ep.frames()


def test_library_plots_leave_the_callers_matplotlib_backend_alone(store, tmp_path):
    """A notebook's inline backend must survive ltdata's own pictures (stats, learning curve, sync QA)."""
    import matplotlib

    from ltdata.policy.train import plot_learning_curve
    from ltdata.stats import stats_png

    before = matplotlib.get_backend()
    matplotlib.use("pdf")  # stands in for the notebook's inline backend: anything but Agg
    try:
        stats_png(store, tmp_path / "stats.png")
        plot_learning_curve([{"step": 1, "train_loss": 1.0}, {"step": 2, "train_loss": 0.5, "val_loss": 0.7}],
                            tmp_path / "curve.png")
        assert matplotlib.get_backend() == "pdf"
        assert (tmp_path / "stats.png").read_bytes()[:4] == b"\x89PNG"
        assert (tmp_path / "curve.png").read_bytes()[:4] == b"\x89PNG"
    finally:
        matplotlib.use(before)
