"""Per-episode work on a Ray cluster, behind the same interface as `LocalExecutor`.

Tasks are the stages' own pure functions; the parent keeps planning, ordering and committing, so
the output is the local executor's byte for byte. What Ray adds, and how it is used here:
- at most `max_in_flight` tasks submitted at a time (results stream back; the parent's memory stays
  flat however many items there are);
- a task whose worker process or node dies is run again (Ray's `max_retries`); a task that raises
  is not (an ltdata reject is a result, not a crash: the stages return rejects as values);
- each task reserves the CPUs and memory its stage declares with `task_resources` (base.py);
- inputs and outputs must be paths every worker sees (a shared filesystem): `check_paths` asks one
  task on every node before any work starts.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import InputError, UsageError
from ..extras import require_extra
from .base import DEFAULT_RESOURCES, STARTUP_GRACE_S, OnFailure, TaskResources, failed, set_task_cpus
from .local import Deadline, time_limit

DEFAULT_MAX_RETRIES = 3


@dataclass(frozen=True)
class KillOnce:
    """Fault injection for tests: the first attempt of the task whose item's text contains `key`
    kills its own worker process (SIGKILL), leaving `marker` behind so the retry runs normally."""

    marker: str
    key: str


def _run_task(fn: Callable[..., Any], item: Any, timeout_s: float, kill_once: KillOnce | None,
              cpus: float = 1.0) -> tuple[str, Any]:
    """The remote body: ("ok", result) or ("timeout", None). Exceptions travel back through Ray."""
    set_task_cpus(cpus)  # what the task reserved (`task_cpus`: e.g. torch threads)
    if kill_once is not None and kill_once.key in str(item) and not os.path.exists(kill_once.marker):
        Path(kill_once.marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    try:
        with time_limit(timeout_s):
            return "ok", fn(item)
    except Deadline:
        return "timeout", None


def _unreadable(readable: Sequence[str], writable: Sequence[str]) -> list[str]:
    """Which of the paths this node cannot read (or, for `writable`, write into)."""
    bad = [p for p in readable if not os.access(p, os.R_OK)]
    bad += [p for p in writable if not os.access(_existing_parent(p), os.W_OK)]
    return bad


def _existing_parent(path: str) -> str:
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    return str(p)


@dataclass
class _Cursor:
    """How far an ordered map has yielded (the look-ahead counts from there)."""

    emitted: int = 0


class RayExecutor:
    """Tasks on Ray: `address` "auto" joins a running cluster, "local" starts one in this process
    (as does None when no cluster runs), anything else is a cluster address (ray.init's)."""

    def __init__(self, address: str | None = None, *, num_cpus: int | None = None, max_in_flight: int | None = None,
                 max_retries: int = DEFAULT_MAX_RETRIES, kill_once: KillOnce | None = None):
        self.ray = require_extra("ray", "ray", "the Ray executor (--executor ray)")
        self._connect(address, num_cpus)
        self.max_retries = max_retries
        self.kill_once = kill_once
        self._max_in_flight = max_in_flight
        self._remote = self.ray.remote(_run_task)
        self._probe = self.ray.remote(_unreadable)

    def _connect(self, address: str | None, num_cpus: int | None) -> None:
        if self.ray.is_initialized():
            return
        quiet = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address in (None, "auto"):
            try:
                self.ray.init(address="auto", **quiet)
                return
            except ConnectionError:
                if address == "auto":
                    raise UsageError("--ray-address auto: no Ray cluster is running here (start one with "
                                     "`ray start --head`, or leave the address out to start a local one)") from None
        if address in (None, "local"):
            self.ray.init(num_cpus=num_cpus, **quiet)
        else:
            self.ray.init(address=address, **quiet)

    @property
    def workers(self) -> int:
        """Task slots of the cluster (its CPUs), as `LocalExecutor.workers` counts processes."""
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)))

    def in_flight(self, resources: TaskResources) -> int:
        """Tasks submitted at a time: the cluster's slots for tasks of this size, twice (one running,
        one ready behind it), unless set."""
        if self._max_in_flight:
            return self._max_in_flight
        return max(1, int(2 * self.workers / max(resources.num_cpus, 1e-3)))

    def check_paths(self, readable: Iterable[Path] = (), writable: Iterable[Path] = ()) -> None:
        """Refuse, before any work, paths a worker node cannot read (or write into)."""
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        readable = [str(Path(p).resolve()) for p in readable]
        writable = [str(Path(p).resolve()) for p in writable]
        nodes = [n for n in self.ray.nodes() if n.get("Alive")]
        refs = {n["NodeManagerAddress"]: self._probe.options(
            num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
        ).remote(readable, writable) for n in nodes}
        for node, ref in refs.items():
            bad = self.ray.get(ref)
            if bad:
                raise InputError(f"Ray worker node {node} cannot reach {', '.join(bad)}: inputs and outputs must be "
                                 "on storage every worker sees (docs/scale.md)")

    def map_unordered(self, fn: Callable[..., Any], items: Iterable[Any], *, timeout_s: float = 0.0,
                      on_failure: OnFailure | None = None) -> Iterator[Any]:
        """fn(item) for every item, in completion order (see `LocalExecutor.map_unordered`)."""
        for _, value in self._stream(fn, items, timeout_s, on_failure, lookahead=None):
            yield value

    def map_ordered(self, fn: Callable[..., Any], items: Iterable[Any], *, timeout_s: float = 0.0,
                    on_failure: OnFailure | None = None, lookahead: int = 0) -> Iterator[Any]:
        """fn(item) for every item, in input order, at most `lookahead` items (default: the in-flight
        bound) handed out beyond the oldest result not yet yielded."""
        resources = getattr(fn, "ltdata_resources", DEFAULT_RESOURCES)
        done: dict[int, Any] = {}
        cursor = _Cursor()
        for index, value in self._stream(fn, items, timeout_s, on_failure, lookahead or self.in_flight(resources),
                                         cursor):
            done[index] = value
            while cursor.emitted in done:
                yield done.pop(cursor.emitted)
                cursor.emitted += 1

    def _stream(self, fn: Callable[..., Any], items: Iterable[Any], timeout_s: float, on_failure: OnFailure | None,
                lookahead: int | None, cursor: _Cursor | None = None) -> Iterator[tuple[int, Any]]:
        """(index, result) as tasks finish; a bounded number in flight, the rest not yet submitted."""
        resources = getattr(fn, "ltdata_resources", DEFAULT_RESOURCES)
        remote = self._remote.options(num_cpus=resources.num_cpus, memory=resources.memory_mb * 2**20 or None,
                                      max_retries=self.max_retries, retry_exceptions=False)
        limit = self.in_flight(resources)
        pending: dict[Any, tuple[int, Any, float]] = {}  # ref -> (index, item, backstop deadline)
        numbered = enumerate(items)
        taken = 0
        exhausted = False
        try:
            while True:
                while not exhausted and len(pending) < limit and _room(taken, cursor, lookahead):
                    nxt = next(numbered, None)
                    if nxt is None:
                        exhausted = True
                        break
                    ref = remote.remote(fn, nxt[1], timeout_s, self.kill_once, resources.num_cpus)
                    pending[ref] = (*nxt, _backstop(timeout_s))
                    taken += 1
                if not pending:
                    return
                yield from self._collect(pending, timeout_s, on_failure)
        finally:
            for ref in pending:
                self.ray.cancel(ref, force=True)

    def _collect(self, pending: dict[Any, tuple[int, Any, float]], timeout_s: float,
                 on_failure: OnFailure | None) -> Iterator[tuple[int, Any]]:
        soonest = min(d for _, _, d in pending.values())
        wait_s = None if soonest == float("inf") else max(0.0, soonest - time.monotonic())
        ready, _ = self.ray.wait(list(pending), num_returns=1, timeout=wait_s)
        for ref in ready:
            index, item, _ = pending.pop(ref)
            yield index, self._outcome(ref, item, timeout_s, on_failure)
        now = time.monotonic()
        for ref in [r for r, (_, _, d) in pending.items() if d <= now]:  # stuck where no alarm could stop it
            index, item, _ = pending.pop(ref)
            self.ray.cancel(ref, force=True)
            yield index, failed(on_failure, item, f"ran past its limit of {timeout_s:g} s and was stopped")

    def _outcome(self, ref: Any, item: Any, timeout_s: float, on_failure: OnFailure | None) -> Any:
        exc = self.ray.exceptions
        try:
            kind, value = self.ray.get(ref)
        except exc.RayTaskError as err:  # the task raised: the stage's own exception, as the local executor gives
            cause = err.cause if isinstance(getattr(err, "cause", None), BaseException) else err
            raise cause from None
        except (exc.WorkerCrashedError, exc.NodeDiedError, exc.OutOfMemoryError, exc.ObjectLostError,
                exc.TaskCancelledError) as err:
            return failed(on_failure, item, f"lost its worker after {self.max_retries} retries "
                                             f"({type(err).__name__})")
        if kind == "timeout":
            return failed(on_failure, item, f"ran past its limit of {timeout_s:g} s and was stopped")
        return value


def _room(taken: int, cursor: _Cursor | None, lookahead: int | None) -> bool:
    """Whether an ordered map may hand out one more item (an unordered one always may)."""
    return lookahead is None or cursor is None or taken < cursor.emitted + lookahead


def _backstop(timeout_s: float) -> float:
    """When the parent gives up on a task the worker's alarm did not stop (C code that never returns):
    its limit twice (it may wait behind one task in its slot) plus a fresh worker's start-up."""
    return time.monotonic() + 2 * timeout_s + STARTUP_GRACE_S if timeout_s > 0 else float("inf")
