"""RLDS (TFDS) datasets: ltdata's writer (TFRecord or ArrayRecord shards), readers for any RLDS dir,
and the publish format (``RldsFormat``).

Everything format-specific goes through tensorflow-datasets' own API: the features are a
``tfds.features.FeaturesDict`` (steps a nested ``tfds.features.Dataset``), an episode is
``features.encode_example`` + TFDS's ``ExampleSerializer``, shards are written with TensorFlow's
``TFRecordWriter`` or ArrayRecord's writer (the ones TFDS' file adapters use) under TFDS'
shard naming, and ``tfds.folder_dataset.write_metadata`` writes dataset_info.json and
features.json. TFDS itself validates neither encoded image sizes nor instruction bytes: we do.

Dataset: ``DATA_DIR/<name>/<version>/``, loadable with ``tfds.builder_from_directory`` and
``tfds.builder(name, data_dir=DATA_DIR)`` (ArrayRecord: ``tfds.data_source``). One RLDS episode
per output episode; the step/terminal conventions are in docs/rlds.md and :func:`step_flags`.
TensorFlow and TFDS are imported lazily (``load_tfds``): ``ltdata`` imports without them.
"""

from .encode import EpisodeEncoder, RldsEpisode
from .format import RldsFormat, step_instructions
from .reader import feature_at, find_dataset, iter_episodes, open_builder
from .spec import EPISODE_METADATA, RldsSpec, build_features, built_features, check_dataset_name, check_jpeg_quality
from .values import (
    IMAGE_COLUMN,
    JPEG_QUALITY,
    STAGE,
    check_image,
    encode_jpeg,
    instruction_array,
    instruction_text,
    load_tfds,
    step_flags,
)
from .writer import VARIANT_SUFFIX, ShardWriter, WriteSummary, write_dataset

__all__ = [
    "EPISODE_METADATA", "IMAGE_COLUMN", "JPEG_QUALITY", "STAGE", "VARIANT_SUFFIX",
    "EpisodeEncoder", "RldsEpisode", "RldsFormat", "RldsSpec", "ShardWriter", "WriteSummary",
    "build_features", "built_features", "check_dataset_name", "check_image", "check_jpeg_quality", "encode_jpeg",
    "feature_at", "find_dataset", "instruction_array", "instruction_text", "iter_episodes", "load_tfds",
    "open_builder", "step_flags", "step_instructions", "write_dataset",
]
