"""Where per-episode work runs: stages hand pure functions of (inputs, config) to an executor and
merge the results themselves. `local` is this machine's worker processes (`local.py`), `ray` a Ray
cluster (`ray.py`, the optional [ray] extra); both meet the contract in `base.py`."""

from __future__ import annotations

from ..errors import UsageError
from .base import (
    DEFAULT_RESOURCES,
    Executor,
    OnFailure,
    TaskResources,
    WorkerLost,
    set_task_cpus,
    task_cpus,
    task_resources,
)
from .local import LocalExecutor, die_with_parent, fork_if_available
from .process import start_child

__all__ = ["DEFAULT_RESOURCES", "EXECUTORS", "Executor", "LocalExecutor", "OnFailure", "TaskResources", "WorkerLost",
           "die_with_parent", "fork_if_available", "make_executor", "set_task_cpus", "start_child", "task_cpus",
           "task_resources"]

EXECUTORS = ("local", "ray")


def make_executor(kind: str = "local", workers: int | None = None, ray_address: str | None = None) -> Executor:
    """The executor a command asked for: `local` with `workers` processes (default 1), or `ray` at
    `ray_address` (see `RayExecutor`; Ray is the optional [ray] extra). A Ray instance started here
    (no cluster running, or address "local") gets `workers` CPUs, default all of this machine's;
    a running cluster brings its own."""
    if kind == "local":
        return LocalExecutor(workers or 1)
    if kind == "ray":
        from .ray import RayExecutor

        return RayExecutor(ray_address or None, num_cpus=workers)
    raise UsageError(f"unknown executor {kind!r}; choose from {', '.join(EXECUTORS)}")
