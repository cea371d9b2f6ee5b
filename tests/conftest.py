"""Shared fixtures: small synthetic raw episodes with ground truth. No network at test time."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("USE_TF", "0")
os.environ.setdefault("MPLBACKEND", "Agg")

from ltdata.sources.synthetic import SyntheticSpec, Truth, generate_corpus, write_synthetic_episode  # noqa: E402
from tests.support.pipelines import small_pipeline  # noqa: E402


@pytest.fixture(scope="session")
def raw_corpus(tmp_path_factory) -> tuple[Path, list[Truth]]:
    """Three 12 s episodes, latencies 50-150 ms, jitter, 2 % drops. Read-only: copy before editing."""
    root = tmp_path_factory.mktemp("raw_corpus")
    truths = generate_corpus(root, 3, seed=7, latency_range=(0.05, 0.15), duration_s=12.0)
    return root, truths


@pytest.fixture(scope="session")
def latency_corpus(tmp_path_factory) -> tuple[Path, list[Truth]]:
    """Three 20 s 640x360 episodes of one robot/camera (latency 110 ms): enough motion to estimate it."""
    root = tmp_path_factory.mktemp("latency_corpus")
    truths = generate_corpus(root, 3, seed=11, latency_range=(0.11, 0.11), duration_s=20.0, width=640, height=360,
                             bit_rate=1_000_000)
    return root, truths


@pytest.fixture
def make_episode(tmp_path):
    """Write one synthetic episode: make_episode(episode_id="e", **SyntheticSpec fields)."""

    def make(episode_id: str = "ep", raw_dir: Path | None = None, **kw) -> tuple[Path, Truth]:
        root = raw_dir or tmp_path / "raw"
        kw.setdefault("duration_s", 6.0)
        truth = write_synthetic_episode(root, SyntheticSpec(episode_id=episode_id, **kw))
        return root / episode_id, truth

    return make


# ---------------------------------------------------------------------------- ingested stores
# Module-scoped: every test module that asks gets its own, built once (tests copy them before editing).


@pytest.fixture(scope="module")
def base_store(raw_corpus, tmp_path_factory) -> Path:
    """`raw_corpus` ingested with `small_pipeline()`. Read-only: `store_dir` copies it."""
    from ltdata.stages.ingest import ingest

    raw, _ = raw_corpus
    out = tmp_path_factory.mktemp("labels_store") / "store"
    ingest(raw, out, small_pipeline(), qa_plots=False)
    return out


@pytest.fixture
def store_dir(base_store, tmp_path) -> Path:
    """A copy of `base_store` to edit."""
    dst = tmp_path / "store"
    shutil.copytree(base_store, dst)
    return dst
