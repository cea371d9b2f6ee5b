"""The executor contract: what a stage hands over (a pure function and items), what it gets back
(results, or `on_failure(item, why)` for a task that was stopped or lost its worker), and what a
task declares it needs (`task_resources`). Implementations: `local` (this machine's processes) and
`ray` (a Ray cluster)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from ..errors import EXIT_FAILURE, LtdataError

STARTUP_GRACE_S = 120.0  # a fresh worker's import time, on top of the task's own limit

OnFailure = Callable[[Any, str], Any]


@dataclass(frozen=True)
class TaskResources:
    """What one task of a stage reserves where an engine schedules by resources (Ray); the local
    executor runs one task per worker process whatever it declares."""

    num_cpus: float = 1.0
    memory_mb: int = 0  # 0: no reservation


DEFAULT_RESOURCES = TaskResources()

_task_cpus: list[float] = []  # set in an executor's worker: the cores a task there may use


def set_task_cpus(cpus: float) -> None:
    """Called by an executor in its worker before each task: the cores that task may use."""
    _task_cpus[:] = [max(1.0, float(cpus))]


def task_cpus() -> float | None:
    """The cores the running task may use when an executor runs it in a worker process (its share of
    the machine, or its reservation on a Ray node); None in the caller's own process, whose thread
    settings are the caller's to make."""
    return _task_cpus[0] if _task_cpus else None


def task_resources(num_cpus: float = 1.0, memory_mb: int = 0) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Declare a stage task's needs where the task is defined (docs/scale.md says how they were chosen)."""

    def mark(fn: Callable[..., Any]) -> Callable[..., Any]:
        fn.ltdata_resources = TaskResources(num_cpus, memory_mb)  # type: ignore[attr-defined]
        return fn

    return mark


class WorkerLost(LtdataError):
    """A task ran past its time limit or lost its worker, and the stage gave no `on_failure`."""

    exit_code = EXIT_FAILURE


class Executor(Protocol):
    def map_unordered(self, fn: Callable[..., Any], items: Iterable[Any], *, timeout_s: float = 0.0,
                      on_failure: OnFailure | None = None) -> Iterator[Any]:
        """Yield fn(item) for every item, in completion order.

        With `timeout_s` > 0 an item still running after that many seconds is stopped; it, and an
        item whose worker died, yields ``on_failure(item, why)`` instead (or raises WorkerLost).
        """

    def map_ordered(self, fn: Callable[..., Any], items: Iterable[Any], *, timeout_s: float = 0.0,
                    on_failure: OnFailure | None = None, lookahead: int = 0) -> Iterator[Any]:
        """As `map_unordered`, but in input order; `items` are taken lazily, at most `lookahead`
        (0: the executor's default) beyond the oldest result not yet yielded."""

    def check_paths(self, readable: Iterable[Path] = (), writable: Iterable[Path] = ()) -> None:
        """Refuse, before any work, input paths a worker cannot read or output paths it cannot write
        into (InputError naming the worker and the path)."""


def failed(on_failure: OnFailure | None, item: Any, why: str) -> Any:
    """What a stopped or lost task yields: the stage's `on_failure`, else WorkerLost."""
    if on_failure is None:
        raise WorkerLost(f"a task {why}")
    return on_failure(item, why)
