"""Shared by the hostile-input ingest tests: a store already holding two episodes, and file hashes
that show those episodes untouched."""

from __future__ import annotations

import hashlib
import os
import shutil

import pytest

from ltdata.sources.synthetic import SyntheticSpec, write_synthetic_episode
from ltdata.stages.ingest import ingest
from ltdata.store import Store

from .conftest import small_pipeline

KEPT = ("keep1", "keep2")


@pytest.fixture(scope="module")
def seed_store(tmp_path_factory):
    """A store holding two good episodes (read-only: `store` copies it)."""
    root = tmp_path_factory.mktemp("seed")
    for i, eid in enumerate(KEPT):
        write_synthetic_episode(root / "raw", SyntheticSpec(episode_id=eid, duration_s=3.0, seed=20 + i))
    ingest(root / "raw", root / "store", small_pipeline(), qa_plots=False)
    return root / "store"


@pytest.fixture
def store(seed_store, tmp_path):
    dst = tmp_path / "store"
    shutil.copytree(seed_store, dst)
    return dst


def tree_digest(root):
    """sha256 of every file under `root` (symlinks not followed), by relative path."""
    out = {}
    for dirpath, _, files in os.walk(root):
        for name in files:
            p = os.path.join(dirpath, name)
            if not os.path.islink(p):
                with open(p, "rb") as fh:
                    out[os.path.relpath(p, root)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def kept_digest(store):
    """The files of the two seeded episodes (their directories and ingest results)."""
    out = {}
    for eid in KEPT:
        out.update({f"{eid}/{k}": v for k, v in tree_digest(store / "episodes" / eid).items()})
        out[f"log/{eid}"] = hashlib.sha256((store / "ingest_log" / f"{eid}.json").read_bytes()).hexdigest()
    return out


def assert_kept(store, before):
    assert kept_digest(store) == before
    assert set(KEPT) <= set(Store.open(store).episode_ids())
