"""LeRobot dataset v3.0: layout, video, stats, writer, the one reader, validate, merge, and the
publish format (``LeRobotFormat``). ``from ltdata.formats import lerobot as lerobot_fmt`` gives the
whole public surface below."""

from ..plan import VideoCodec
from .format import LeRobotFormat, lanes
from .layout import (
    CHUNK_FILE,
    CODEBASE_VERSION,
    DATA_PATH,
    DEFAULT_FEATURES,
    EPISODES_PATH,
    INFO_PATH,
    SIDECAR_DIR,
    STATS_PATH,
    TASKS_PATH,
    TIMESTAMP_TOLERANCE_S,
    VIDEO_PATH,
    DatasetSpec,
    FilePosition,
    data_schema,
    split_indices,
    split_ranges_text,
    vector_feature,
    video_feature,
)
from .merge import merge
from .reader import (
    DatasetReader,
    is_lerobot_dataset,
    read_data,
    read_episodes,
    read_info,
    read_sidecar,
    read_stats,
    read_tasks,
    spec_from_info,
)
from .stats import QUANTILES, aggregate_stats, hist_stats, image_hist, vector_stats, write_stats
from .validate import INFO_KEYS, Violation, validate
from .video import VideoPiece, VideoSpan, iter_video_frames, open_encoder, video_frame_times
from .writer import (
    DatasetWriter,
    EpisodeData,
    ExistingState,
    existing_state,
    write_episode_rows,
    write_info,
    write_sidecar,
    write_tasks,
)

__all__ = [
    "CHUNK_FILE", "CODEBASE_VERSION", "DATA_PATH", "DEFAULT_FEATURES", "EPISODES_PATH", "INFO_KEYS", "INFO_PATH",
    "QUANTILES", "SIDECAR_DIR", "STATS_PATH", "TASKS_PATH", "TIMESTAMP_TOLERANCE_S", "VIDEO_PATH",
    "DatasetReader", "DatasetSpec", "DatasetWriter", "EpisodeData", "ExistingState", "FilePosition", "LeRobotFormat",
    "VideoCodec", "VideoPiece", "VideoSpan", "Violation",
    "aggregate_stats", "data_schema", "existing_state", "hist_stats", "image_hist", "is_lerobot_dataset",
    "iter_video_frames", "lanes", "merge", "open_encoder", "read_data", "read_episodes", "read_info", "read_sidecar",
    "read_stats", "read_tasks", "spec_from_info", "split_indices", "split_ranges_text", "validate", "vector_feature",
    "vector_stats", "video_feature",
    "video_frame_times", "write_episode_rows", "write_info", "write_sidecar", "write_stats", "write_tasks",
]
