"""The contract between the publish stage and a dataset format.

The stage plans output episodes, decodes each store episode once in a worker and feeds every
output episode's frames to the format's sinks (`Format.sinks`, worker side); the parent then
hands the finished episodes, in plan order, to `Format.write`. A format is configured by the
pipeline (`bind`), names what its output depends on beyond the job (`settings`, part of the
publish fingerprints), recognises its own datasets (`is_dataset`) and lists the episodes one
already holds (`published_keys`, for --append). The registry of formats is `formats.registry`.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from .plan import Job, PlannedEpisode, PublishedEpisode

if TYPE_CHECKING:  # only for the signature of `bind`
    from ..config import Pipeline
    from ..store import Store


class EpisodeSink(Protocol):
    """Worker side of a format: takes one output episode's frames, camera by camera, in order."""

    def add_frame(self, camera: str, rgb: np.ndarray) -> None: ...

    def finish(self, episode: PublishedEpisode) -> dict[str, Any]:
        """Close and return JSON-able artifacts for the writer; files it made are listed under
        "pieces" as {name: {"path": ...}} (a resume checks they still exist). `episode`
        holds everything but the artifacts, for formats that serialize whole episodes in the worker."""

    def abort(self) -> None: ...


class Format(Protocol):
    """A publish target. `--format NAME` picks one from `formats.registry.FORMATS`."""

    name: str

    def bind(self, pipeline: Pipeline, store: Store) -> Format:
        """The format configured for this publish (the registry holds unconfigured ones); it travels
        (pickled) to the workers. Checks its settings before any work starts."""

    def settings(self) -> dict[str, Any]:
        """What the output depends on beyond the job (part of the publish fingerprints)."""

    def sinks(self, job: Job, work_dir: Path, episodes: tuple[PlannedEpisode, ...]) -> list[EpisodeSink]:
        """One sink per episode of a store episode (in plan order), made together so that a format
        may share work between them."""

    def is_dataset(self, path: Path) -> bool: ...

    def published_keys(self, path: Path) -> set[str]:
        """Keys of the episodes an existing dataset already holds (for --append)."""

    def fingerprint(self, path: Path) -> str | None:
        """The publish fingerprint an existing dataset at `path` was written with (None: none)."""

    def summary(self, path: Path) -> dict[str, Any]:
        """episodes, frames, tasks and episodes per split of an existing dataset (an up-to-date publish)."""

    def write(self, root: Path, job: Job, episodes: Iterator[PublishedEpisode], info: dict[str, Any],
              append_from: Path | None) -> dict[str, Any]:
        """Write the whole dataset into `root` (a temporary folder); returns the same counts as `summary`."""


__all__ = ["EpisodeSink", "Format", "Job", "PlannedEpisode", "PublishedEpisode"]
