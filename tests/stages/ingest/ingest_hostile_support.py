"""Shared by the hostile-input ingest tests: file hashes that show the episodes of their store
(`seed_store` / `store` in conftest.py: two episodes, `KEPT`) untouched."""

from __future__ import annotations

import hashlib
import os

from ltdata.store import Store

from .conftest import KEPT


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
