"""The one progress callback shape every stage reports through: ``progress(ProgressEvent(...))``.

A stage knows its phases (ingest: latency, sync; relabel-join: read, index; publish: episodes; a seek
proxy: frames) and, per phase, either counts items as they finish (``advance``) or knows where it
stands (``done`` of ``total``). The CLI turns events into progress bars; a notebook may print them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class ProgressEvent:
    phase: str  # what is being counted: "latency", "sync", "read", "index", "publish", "proxy", ...
    advance: int = 0  # items finished since the last event of this phase
    done: int | None = None  # items finished so far, when the stage counts them itself
    total: int | None = None  # items in this phase, when known
    hours: float = 0.0  # hours of data the `advance` items held (ingest)

    @property
    def fraction(self) -> float | None:
        """Share of the phase done, when the stage knows its total."""
        if self.done is None or not self.total:
            return None
        return self.done / self.total


Progress = Callable[[ProgressEvent], None]


def report(progress: Progress | None, phase: str, advance: int = 0, *, done: int | None = None,
           total: int | None = None, hours: float = 0.0) -> None:
    """Send one event if the caller asked for progress (stages call this instead of testing for None)."""
    if progress is not None:
        progress(ProgressEvent(phase, advance, done, total, hours))
