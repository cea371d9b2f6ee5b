"""Reading any RLDS (TFDS) dataset directory: find it, open it with TFDS, walk its episodes."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ... import schema
from ...errors import InputError
from .spec import set_path
from .values import load_tfds


def find_dataset(path: str | Path) -> Path:
    """The TFDS dataset directory at `path`, or inside it as <name>/<version>/ (a data_dir)."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: not a directory")
    if (path / "dataset_info.json").is_file():
        return path
    found = sorted(p.parent for p in path.glob("*/*/dataset_info.json"))
    if len(found) == 1:
        return found[0]
    if found:
        raise InputError(f"{path}: holds several TFDS datasets ({', '.join(str(p.relative_to(path)) for p in found)}); "
                          "give one of them")
    raise InputError(f"{path}: not a TFDS dataset directory (no dataset_info.json here or in <name>/<version>/)")


def open_builder(path: str | Path):
    """tfds.builder_from_directory with a clear error for directories TFDS cannot read."""
    tfds = load_tfds()
    ds_dir = find_dataset(path)
    if not (ds_dir / "features.json").is_file():
        raise InputError(f"{ds_dir}: no features.json; TFDS cannot tell what the dataset holds")
    try:
        return tfds.builder_from_directory(str(ds_dir))
    except Exception as exc:
        raise InputError(f"{ds_dir}: TFDS cannot open it: {exc}") from None


def feature_at(features: Any, path: str) -> Any:
    """The feature at a "/" path inside a FeaturesDict (descending into the steps Dataset); None if absent."""
    tfds = load_tfds()
    node = features
    for part in path.split("/"):
        if isinstance(node, tfds.features.Dataset):
            node = node.feature
        if not isinstance(node, tfds.features.FeaturesDict) or part not in node.keys():
            return None
        node = node[part]
    return node


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, dict):
        out: dict[str, Any] = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}/"))
        return out
    return {prefix[:-1]: tree}


def _stack_steps(steps: Any) -> dict[str, np.ndarray]:
    """Steps as given by tf.data (an iterable of step dicts) or a data source (dict or list) -> path -> array."""
    if isinstance(steps, dict):
        return {k: np.asarray(v) for k, v in _flatten(steps).items()}
    rows = [_flatten(s) for s in steps]
    if not rows:
        return {}
    return {k: np.asarray([r[k] for r in rows], dtype=object if isinstance(rows[0][k], bytes) else None)
            for k in rows[0]}


def iter_episodes(builder: Any, split: str,
                  image_keys: Iterable[str]) -> Iterator[tuple[dict[str, Any], dict[str, np.ndarray]]]:
    """(top-level values flattened by "/" path, steps stacked by path) per episode, in file order.

    Images stay encoded (bytes). TFRecord datasets are read with tf.data, ArrayRecord ones with
    tfds.data_source (no TensorFlow)."""
    tfds = load_tfds()
    decoders: dict[str, Any] = {}
    for key in image_keys:
        set_path(decoders, key, tfds.decode.SkipDecoding())
    decoders = {schema.RLDS_STEPS: decoders} if decoders else {}
    fmt = str(builder.info.file_format.value if builder.info.file_format else "tfrecord")
    if "array_record" in fmt:
        source = builder.as_data_source(split=split, decoders=decoders or None)
        examples: Iterable[Any] = (source[i] for i in range(len(source)))
    else:
        # one shard at a time: episodes come in shard order (TFDS otherwise interleaves 16 shards)
        ds = builder.as_dataset(split=split, decoders=decoders or None, shuffle_files=False,
                                read_config=tfds.ReadConfig(interleave_cycle_length=1))
        examples = tfds.as_numpy(ds)
    for ex in examples:
        top = {k: v for k, v in _flatten({k: v for k, v in ex.items() if k != schema.RLDS_STEPS}).items()}
        yield top, _stack_steps(ex[schema.RLDS_STEPS])
