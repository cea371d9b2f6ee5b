"""What an RLDS dataset holds (``RldsSpec``) and its TFDS features, built once per process."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from ... import schema
from ...errors import LtdataError, UsageError
from ...ids import check_id
from ...schema import INSTRUCTION_LENGTH
from .values import JPEG_QUALITY, load_tfds

# The publish split -> its RLDS name: Octo/Open-X loaders look for "val" (ltdata up to 0.2 wrote "validation";
# an import asked for either name reads the other, SPLIT_ALIASES).
RLDS_SPLITS = {"train": "train", "validation": "val"}
SPLIT_ALIASES = {"val": "validation", "validation": "val"}

# Episode metadata ltdata writes: name -> kind ("text" | "int" | "float").
EPISODE_METADATA = {
    "episode_id": "text",  # the output episode's key (segment id, or "<episode>:run<r>")
    "source_episode_id": "text",  # the collect episode (store episode id)
    "run": "int",
    "first_step": "int",  # inclusive step range within the run
    "last_step": "int",
    "split": "text",
    "annotator": "text",
    "segment_id": "text",
    "instruction_raw": "text",
    "latency_s": "float",  # camera latency the primary camera's frames were placed with
    "segments": "text",  # --layout collect: JSON list of the run's labeled segments
}


@dataclass(frozen=True)
class RldsSpec:
    """What one RLDS dataset holds. Cameras: the primary one first (it becomes observation/rgb)."""

    name: str
    version: str
    width: int
    height: int
    cameras: tuple[str, ...]
    control_rate_hz: float
    variant: str = "tfrecord"
    shard_bytes: int = 256 << 20
    jpeg_quality: int = JPEG_QUALITY

    def __post_init__(self) -> None:
        check_jpeg_quality(self.jpeg_quality)

    @property
    def dataset_dir(self) -> str:
        return f"{self.name}/{self.version}"

    def image_keys(self) -> dict[str, str]:
        return {cam: schema.rlds_image_key(cam, i == 0) for i, cam in enumerate(self.cameras)}


def check_dataset_name(name: Any, version: Any) -> None:
    """`rlds.name` and `rlds.version` become folders (DATA_DIR/<name>/<version>/): the id rule of
    ltdata/ids.py, and TFDS' own rules (a snake_case name, an x.y.z version)."""
    try:
        check_id(name, "[rlds] name")
        check_id(version, "[rlds] version")
    except LtdataError as exc:
        raise UsageError(str(exc)) from None
    if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
        raise UsageError(f"[rlds] name {name!r}: TFDS dataset names are snake_case (a-z, 0-9, _; a letter first)")
    if not re.fullmatch(r"\d+\.\d+\.\d+", version):
        raise UsageError(f"[rlds] version {version!r}: TFDS versions are MAJOR.MINOR.PATCH, e.g. 1.0.0")


def check_jpeg_quality(q: Any) -> None:
    if isinstance(q, bool) or not isinstance(q, int) or not 1 <= q <= 100:
        raise UsageError(f"[rlds] jpeg_quality {q!r}: must be an integer in 1..100")


def set_path(tree: dict[str, Any], path: str, value: Any) -> None:
    *parents, leaf = path.split("/")
    for p in parents:
        tree = tree.setdefault(p, {})
    tree[leaf] = value


def build_features(spec: RldsSpec):
    """The dataset's tfds.features.FeaturesDict (names from ltdata.schema)."""
    tfds = load_tfds()
    F = tfds.features
    step: dict[str, Any] = {}
    for key in spec.image_keys().values():
        set_path(step, key, F.Image(shape=(spec.height, spec.width, 3), dtype=np.uint8, encoding_format="jpeg"))
    for f in schema.VECTOR_FEATURES:
        set_path(step, f.rlds, F.Tensor(shape=f.shape, dtype=np.float32))
    set_path(step, schema.RLDS_INSTRUCTION, F.Tensor(shape=(INSTRUCTION_LENGTH,), dtype=np.int32))
    step[schema.RLDS_LANGUAGE] = F.Text()
    step[schema.RLDS_REWARD] = F.Scalar(dtype=np.float32)
    step[schema.RLDS_DISCOUNT] = F.Scalar(dtype=np.float32)
    for flag in (schema.RLDS_IS_FIRST, schema.RLDS_IS_LAST, schema.RLDS_IS_TERMINAL):
        step[flag] = F.Scalar(dtype=np.bool_)
    kinds = {"text": F.Text(), "int": F.Scalar(dtype=np.int64), "float": F.Scalar(dtype=np.float32)}
    meta = {k: kinds[kind] for k, kind in EPISODE_METADATA.items()}
    # episode_id also top-level, where the public Language-Table datasets have it (`episode["episode_id"]`)
    return F.FeaturesDict({schema.RLDS_STEPS: F.Dataset(step), schema.RLDS_EPISODE_METADATA: meta,
                           schema.RLDS_EPISODE_ID: F.Text()})


_BUILT: dict[tuple[int, int, tuple[str, ...]], tuple[Any, Any]] = {}  # per process: building TFDS features is slow


def built_features(spec: RldsSpec) -> tuple[Any, Any]:
    """(FeaturesDict, TFDS ExampleSerializer) of `spec`, built once per process (forked workers inherit them)."""
    key = (spec.height, spec.width, spec.cameras)  # everything build_features reads
    if key not in _BUILT:
        features = build_features(spec)  # imports TFDS (with a clear error when it is missing)
        from tensorflow_datasets.core.example_serializer import ExampleSerializer

        _BUILT[key] = (features, ExampleSerializer(features.get_serialized_info()))
    return _BUILT[key]
