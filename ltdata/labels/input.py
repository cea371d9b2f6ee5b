"""What every label reader returns: raw labels in one Arrow schema, and the file they came from.

Shared by the native readers (`readers`) and the Label Studio reader (`label_studio`), so neither
imports the other's module for it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa

from ..schema import Reject, Stage

__all__ = ["LABEL_INPUT_SCHEMA", "STAGE", "LabelFile"]

STAGE = Stage.RELABEL_JOIN

# What every reader returns (times still in their unit; frames 0-based).
LABEL_INPUT_SCHEMA = pa.schema([
    ("episode_id", pa.string()),
    ("start", pa.float64()),
    ("end", pa.float64()),
    ("unit", pa.string()),  # "s" | "frame" | null (no unit: rejected)
    ("instruction_raw", pa.string()),
    ("annotator", pa.string()),
    ("label_id", pa.string()),
    ("source_file", pa.string()),
    ("source_row", pa.int64()),
])


@dataclass
class LabelFile:
    """One label file read: its labels plus file-level rejects (a file that cannot be read at all)."""

    path: Path
    labels: pa.Table
    rejects: list[Reject] = field(default_factory=list)
