"""Where per-episode work runs: stages hand pure functions of (inputs, config) to an executor and
merge the results themselves. `local` is this machine's worker processes (`local.py`), `ray` a Ray
cluster (`ray.py`, the optional [ray] extra); both meet the contract in `base.py`."""

from __future__ import annotations

from ..errors import UsageError
from .base import DEFAULT_RESOURCES, Executor, OnFailure, TaskResources, WorkerLost, task_resources
from .local import LocalExecutor, die_with_parent, fork_if_available

__all__ = ["DEFAULT_RESOURCES", "EXECUTORS", "Executor", "LocalExecutor", "OnFailure", "TaskResources", "WorkerLost",
           "die_with_parent", "fork_if_available", "make_executor", "task_resources"]

EXECUTORS = ("local", "ray")


def make_executor(kind: str = "local", workers: int = 1, ray_address: str | None = None) -> Executor:
    """The executor a command asked for: `local` with `workers` processes, or `ray` at `ray_address`
    (see `RayExecutor`; Ray is the optional [ray] extra)."""
    if kind == "local":
        return LocalExecutor(workers)
    if kind == "ray":
        from .ray import RayExecutor

        return RayExecutor(ray_address)
    raise UsageError(f"unknown executor {kind!r}; choose from {', '.join(EXECUTORS)}")
