"""The hostile-input ingest tests' seed store: two good episodes that every rejected input must leave
unchanged."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from ltdata.sources.synthetic import SyntheticSpec, write_synthetic_episode
from tests.support.pipelines import small_pipeline

KEPT = ("keep1", "keep2")  # the episodes of `seed_store`


@pytest.fixture(scope="module")
def seed_store(tmp_path_factory) -> Path:
    """A store holding two good episodes (`KEPT`), for the hostile-input ingest tests. Read-only:
    `store` copies it."""
    from ltdata.stages.ingest import ingest

    root = tmp_path_factory.mktemp("seed")
    for i, eid in enumerate(KEPT):
        write_synthetic_episode(root / "raw", SyntheticSpec(episode_id=eid, duration_s=3.0, seed=20 + i))
    ingest(root / "raw", root / "store", small_pipeline(), qa_plots=False)
    return root / "store"


@pytest.fixture
def store(seed_store, tmp_path) -> Path:
    """A copy of `seed_store` to ingest into (modules with a `store` of their own override this one)."""
    dst = tmp_path / "store"
    shutil.copytree(seed_store, dst)
    return dst
