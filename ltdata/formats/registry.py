"""The formats `ltdata publish --format NAME` can write. A new format: a package beside lerobot/ and
rlds/ with a class that meets `ltdata.formats.base.Format`, and one line here."""

from __future__ import annotations

from ..errors import UsageError
from .base import Format
from .lerobot import LeRobotFormat
from .rlds import RldsFormat

FORMATS: dict[str, Format] = {"lerobot": LeRobotFormat(), "rlds": RldsFormat()}


def get_format(name: str) -> Format:
    """The (unbound) format called `name`."""
    if name not in FORMATS:
        raise UsageError(f"unknown format {name!r}; available: {', '.join(sorted(FORMATS))}")
    return FORMATS[name]
