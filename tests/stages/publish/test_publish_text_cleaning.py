"""The text-cleaning spec relabel-join records travels store -> dataset (LeRobot meta/info.json, RLDS
metadata) -> checkpoint (policy.json) -> the running policy, which cleans live commands with it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pytest

from ltdata.labels.synthetic import write_labels
from ltdata.stages.publish import publish
from ltdata.stages.relabel_join import relabel_join
from ltdata.store import Store
from tests.support.pipelines import small_pipeline

from .test_publish_lerobot_interop import store  # noqa: F401  (module fixture)

RAW_COMMAND = "Push the RED moon\u200b, left!"  # upper case, punctuation and a zero-width space (a format character)
V1_LOWER = "push the red moon\u200b left"  # rule v1 keeps format characters; v2 deletes them


def _pipeline(**kw):
    base = {"publish.codec": "h264", "publish.validation_share": 0.0, "publish.image_width": 80,
            "publish.image_height": 48, "labels.lowercase": True, "labels.min_steps": 1}
    base.update(kw)
    return small_pipeline(**base)


@pytest.fixture(scope="module")
def v1_store(store, tmp_path_factory) -> Path:  # noqa: F811
    """A store relabel-joined with --lowercase whose recorded spec is rule v1 (a store from before v2)."""
    root = tmp_path_factory.mktemp("clean") / "store"
    shutil.copytree(store.root, root)
    st = Store.open(root)
    rows = [{"episode_id": eid, "start_s": 0.5, "end_s": 3.0, "instruction": RAW_COMMAND} for eid in st.episode_ids()]
    labels = write_labels(root.parent / "labels.csv", pa.Table.from_pylist(rows))
    relabel_join(root, [labels], _pipeline(), replace=True)
    meta = json.loads(st.segments_meta_path.read_text())
    assert meta["text_cleaning"]["lowercase"] and meta["text_cleaning"]["version"] == 2
    meta["text_cleaning"]["version"] = 1  # what an older relabel-join recorded: it must still apply v1
    st.segments_meta_path.write_text(json.dumps(meta))
    return root


def test_lerobot_dataset_checkpoint_and_runner_clean_with_the_store_spec(v1_store, tmp_path):
    from ltdata.policy.checkpoint import LavaPolicy, read_meta
    from ltdata.policy.train import train
    from tests.policy.test_train_loop import tiny_config

    spec = Store.open(v1_store).text_cleaning()
    publish(v1_store, tmp_path / "ds", _pipeline())
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["text_cleaning"] == spec
    assert json.loads((tmp_path / "ds" / "meta" / "ltdata" / "info.json").read_text())["text_cleaning"] == spec

    cfg = tiny_config(1)
    cfg.tensorboard = False
    result = train(tmp_path / "ds", tmp_path / "run", cfg)
    assert read_meta(result.checkpoint).text_cleaning == spec  # copied from the dataset, not the default
    policy = LavaPolicy(result.checkpoint)
    policy.reset(RAW_COMMAND)
    assert policy.instruction == V1_LOWER  # lowercased (the store's spec) by rule v1 (the store's version)


def test_rlds_metadata_records_the_spec(v1_store, tmp_path):
    pytest.importorskip("tensorflow_datasets")
    pipe = _pipeline(**{"rlds.name": "lt_clean", "rlds.variant": "array_record"})  # no TensorFlow: quicker
    publish(v1_store, tmp_path / "rlds", pipe, fmt="rlds")
    meta = json.loads((tmp_path / "rlds" / "lt_clean" / "1.0.0" / "metadata.json").read_text())  # TFDS' file
    assert meta["ltdata"]["text_cleaning"] == Store.open(v1_store).text_cleaning()


def test_a_store_without_a_recorded_spec_writes_none(store, tmp_path):  # noqa: F811
    assert store.text_cleaning() is None  # segments written directly: no relabel-join sidecar
    publish(store.root, tmp_path / "ds", _pipeline())
    assert "text_cleaning" not in json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
