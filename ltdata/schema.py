"""The one place for names: store columns, their LeRobot / RLDS / simulator names, units, reject codes.

Every stage imports its feature names from here so the store, the published formats and the
simulator can never drift apart.
"""

from __future__ import annotations

import enum
from dataclasses import asdict, dataclass

NS_PER_S = 1_000_000_000

# Seconds per unit for raw time columns; "auto" picks one from the expected stream rate.
TIME_UNITS: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}

# Language-Table convention: the instruction as UTF-8 bytes, zero padded, int32[512].
INSTRUCTION_LENGTH = 512

STORE_FORMAT = "ltdata-store"
STORE_VERSION = 1
RAW_FORMAT = "ltdata-raw"
RAW_VERSION = 1

# Canonical robot-log columns (raw column names map onto these in the pipeline definition).
ROBOT_TIME = "time"
ROBOT_REQUIRED = ("effector_x", "effector_y", "target_x", "target_y")


@dataclass(frozen=True)
class Feature:
    """A per-step feature and its name in every representation."""

    store: str  # column in the store's steps table
    lerobot: str
    rlds: str  # path inside an RLDS step, "/"-separated
    sim: str | None  # simulator observation key (None: not an observation)
    shape: tuple[int, ...]
    names: tuple[str, ...]
    raw: tuple[str, ...] = ()  # canonical robot-log columns it is built from


EFFECTOR = Feature(
    store="effector_translation",
    lerobot="observation.state",
    rlds="observation/effector_translation",
    sim="effector_translation",
    shape=(2,),
    names=("x", "y"),
    raw=("effector_x", "effector_y"),
)
EFFECTOR_TARGET = Feature(
    store="effector_target_translation",
    lerobot="observation.effector_target",
    rlds="observation/effector_target_translation",
    sim="effector_target_translation",
    shape=(2,),
    names=("x", "y"),
    raw=("target_x", "target_y"),
)
ACTION = Feature(
    store="action",
    lerobot="action",
    rlds="action",
    sim=None,
    shape=(2,),
    names=("dx", "dy"),
)
VECTOR_FEATURES: tuple[Feature, ...] = (EFFECTOR, EFFECTOR_TARGET, ACTION)

# Language: LeRobot keeps it as the episode task, RLDS per step (Open-X) and as int32 bytes
# (Language-Table, read by Octo/OpenVLA), the simulator as int32 bytes.
LEROBOT_TASK = "task"
# `publish --layout collect`: a whole synced run has no single instruction; its episodes carry this
# task (the paper's word for unscripted collect data) and list their labeled segments in the sidecar.
LEROBOT_COLLECT_TASK = "play"
RLDS_LANGUAGE = "language_instruction"
RLDS_INSTRUCTION = "observation/instruction"
SIM_INSTRUCTION = "instruction"
SIM_RGB = "rgb"
RLDS_RGB = "observation/rgb"


def lerobot_image_key(camera: str) -> str:
    return f"observation.images.{camera}"


def lerobot_extra_key(column: str) -> str:
    """Extra robot-log columns carried through to LeRobot."""
    return f"observation.{column}"


# RLDS / Open-X structure: the step fields beside observation and action, and the episode record.
RLDS_STEPS = "steps"
RLDS_REWARD = "reward"
RLDS_DISCOUNT = "discount"
RLDS_IS_FIRST = "is_first"
RLDS_IS_LAST = "is_last"
RLDS_IS_TERMINAL = "is_terminal"
RLDS_EPISODE_METADATA = "episode_metadata"
# top-level in the public Language-Table datasets and ours (also in our episode_metadata)
RLDS_EPISODE_ID = "episode_id"
RLDS_METADATA_EPISODE_ID = "episode_metadata/episode_id"


def rlds_image_key(camera: str, primary: bool) -> str:
    """The primary camera is `observation/rgb` (Language-Table); others keep their name."""
    return RLDS_RGB if primary else f"observation/rgb_{camera}"


# Store steps-table columns per camera (camera name prefixes them).
def frame_index_col(camera: str) -> str:
    return f"{camera}.frame_index"


def capture_col(camera: str) -> str:
    return f"{camera}.capture_ns"


def offset_col(camera: str) -> str:
    return f"{camera}.offset_ns"


class Stage(enum.StrEnum):
    """The `stage` of a reject record: the CLI command that produced it (hyphenated, as typed)."""

    INGEST = "ingest"
    INGEST_RLDS = "ingest-rlds"  # ltdata ingest --from rlds
    RELABEL_JOIN = "relabel-join"
    PUBLISH = "publish"
    PUBLISH_RLDS = "publish-rlds"  # the RLDS writer inside publish
    FRAMES = "frames"
    ANNOTATE = "annotate"


class Reason(enum.StrEnum):
    """Reject reason codes, shared by every stage."""

    # files and containers
    MISSING_FILE = "missing_file"
    UNREADABLE = "unreadable"
    CORRUPT_CONTAINER = "corrupt_container"
    NO_FRAMES = "no_frames"
    FRAME_COUNT_MISMATCH = "frame_count_mismatch"
    BAD_MANIFEST = "bad_manifest"
    # values and times
    MISSING_COLUMN = "missing_column"
    NON_FINITE = "non_finite"
    NON_MONOTONIC_TIME = "non_monotonic_time"
    DUPLICATE_TIME = "duplicate_time"
    IMPLAUSIBLE_TIME_UNIT = "implausible_time_unit"
    NO_OVERLAP = "no_overlap"
    TOO_SHORT = "too_short"
    # synchronization
    FRAME_GAP = "frame_gap"
    ROBOT_GAP = "robot_gap"
    LATENCY_FALLBACK = "latency_fallback"
    # labels
    UNKNOWN_EPISODE = "unknown_episode"
    BAD_RANGE = "bad_range"
    EMPTY_TEXT = "empty_text"
    OUTSIDE_EPISODE = "outside_episode"
    SPANS_GAP = "spans_gap"
    BAD_TIME_UNIT = "bad_time_unit"
    # publishing / decoding
    DECODE_ERROR = "decode_error"
    STORE_MISMATCH = "store_mismatch"
    BAD_FEATURE = "bad_feature"
    DUPLICATE_EPISODE = "duplicate_episode"
    # untrusted input (ingest guards, docs/bad-input.md)
    NOT_AN_EPISODE = "not_an_episode"  # a folder without manifest.json beside the episodes (a note, not an error)
    PATH_OUTSIDE = "path_outside"  # a manifest path leaving its episode folder
    NOT_A_FILE = "not_a_file"  # an input that is a device, FIFO, socket or directory
    TOO_LARGE = "too_large"  # an input file over the pipeline's size limit
    TIMEOUT = "timeout"  # an episode's work ran past inputs.episode_timeout_s (or its worker died)
    OUT_OF_BOUNDS = "out_of_bounds"  # a position outside the physical bounds (workspace box plus margin)
    # names that become paths (ltdata/ids.py), label records that do not match their documented format
    INVALID_ID = "invalid_id"
    BAD_LABEL = "bad_label"
    TEXT_TOO_LONG = "text_too_long"
    # timing (docs/sync.md)
    CLOCK_SLIP = "clock_slip"  # a run of frames off the fitted frame clock: their frame numbers cannot be trusted
    IMPLAUSIBLE_SPAN = "implausible_span"  # a stream's times span far more than its rows take (a clock jump)


@dataclass(frozen=True)
class Reject:
    """One row of the reject report: what was dropped, where it came from, and why."""

    stage: str
    file: str
    record: str
    reason: str
    message: str

    def to_dict(self) -> dict[str, str]:
        return asdict(self)

    def __str__(self) -> str:
        where = f"{self.file}" + (f" [{self.record}]" if self.record else "")
        return f"{self.stage}: {where}: {self.reason}: {self.message}"


REJECT_FIELDS = ("stage", "file", "record", "reason", "message")
