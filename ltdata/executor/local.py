"""The local executor: this machine's worker processes.

`LocalExecutor` runs one worker in-process and more in worker processes of its own (spawned, or
forked where a stage asks for it: `start_method`). Those workers die with their parent
(`die_with_parent`), and a task that runs past its time limit, or whose worker dies, is stopped
and reported through the stage's `on_failure` while the other tasks go on. `map_unordered` yields
results as they finish; `map_ordered` yields them in input order and takes items lazily, at most
`lookahead` beyond the oldest result not yet yielded (bounded memory for big items and results).
This is the only process pool in ltdata: every stage's parallel work goes through an `Executor`.
"""

from __future__ import annotations

import ctypes
import itertools
import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from ..errors import LtdataError
from .base import STARTUP_GRACE_S, OnFailure, failed, set_task_cpus

PR_SET_PDEATHSIG = 1  # linux/prctl.h
PARENT_POLL_S = 0.5  # the fallback watch's period
SHUTDOWN_WAIT_S = 5.0


def die_with_parent(parent_pid: int | None = None) -> None:
    """Worker initializer: end this process when its parent ends, even by ``kill -9``.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``; everywhere: a daemon thread that exits when the
    parent pid changes (the fallback, which also catches a parent that died before prctl ran).
    Every worker of `LocalExecutor` runs it first.
    """
    parent = os.getppid() if parent_pid is None else parent_pid
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - a libc without prctl: the watch remains
            pass
    if os.getppid() != parent:
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), name="ltdata-parent-watch", daemon=True).start()


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(PARENT_POLL_S)
        if os.getppid() != parent:
            os._exit(1)


def fork_if_available() -> str:
    """"fork" where the OS has it (Linux), else "spawn": for workers that should inherit what the
    parent already built instead of importing and building it again."""
    return "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"


class LocalExecutor:
    """In-process for one worker, worker processes for more (`start_method`: "spawn", or "fork" where
    the OS has it, for workers that should inherit what the parent already built)."""

    def __init__(self, workers: int = 1, start_method: str = "spawn"):
        self.workers = max(1, int(workers))
        if start_method not in multiprocessing.get_all_start_methods():
            raise LtdataError(f"start method {start_method!r} is not available here; "
                              f"choose one of {multiprocessing.get_all_start_methods()}")
        self.start_method = start_method

    def map_unordered(self, fn: Callable[..., Any], items: Iterable[Any], *, timeout_s: float = 0.0,
                      on_failure: OnFailure | None = None) -> Iterator[Any]:
        yield from self._map(fn, items, timeout_s, on_failure, ordered=False, lookahead=0)

    def map_ordered(self, fn: Callable[..., Any], items: Iterable[Any], *, timeout_s: float = 0.0,
                    on_failure: OnFailure | None = None, lookahead: int = 0) -> Iterator[Any]:
        yield from self._map(fn, items, timeout_s, on_failure, ordered=True, lookahead=lookahead or 2 * self.workers)

    def check_paths(self, readable: Iterable[Path] = (), writable: Iterable[Path] = ()) -> None:
        """Nothing to check: the workers run on this machine, where the stage already opened its paths."""

    def _map(self, fn: Callable[..., Any], items: Iterable[Any], timeout_s: float, on_failure: OnFailure | None,
             ordered: bool, lookahead: int) -> Iterator[Any]:
        items = iter(items)
        head = list(itertools.islice(items, 2))  # a single item runs in-process: no worker start
        if self.workers == 1 or len(head) <= 1:
            yield from _map_inline(fn, itertools.chain(head, items), timeout_s, on_failure)
            return
        pool = _Pool(multiprocessing.get_context(self.start_method), fn, self.workers, timeout_s, on_failure)
        yield from pool.run(itertools.chain(head, items), ordered, lookahead)


# ---------------------------------------------------------------------------- in-process


class Deadline(BaseException):
    """Raised by the alarm inside an in-process task (a BaseException: `except Exception` cannot swallow it)."""


@contextmanager
def time_limit(seconds: float) -> Iterator[None]:
    """Interrupt the block after `seconds` (SIGALRM: Python code, and C calls once they return).

    No limit where no alarm can be set (not the main thread, no SIGALRM). An alarm someone else set
    (e.g. a test runner's timeout) is kept: it fires first if it is due first, else it is re-armed after.
    """
    usable = seconds > 0 and hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()
    theirs = signal.getitimer(signal.ITIMER_REAL)[0] if usable else 0.0
    if not usable or 0 < theirs <= seconds:
        yield
        return

    def fire(signum: int, frame: Any) -> None:
        raise Deadline()

    start = time.monotonic()
    previous = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, signal.SIG_DFL if previous is None else previous)
        if theirs:
            signal.setitimer(signal.ITIMER_REAL, max(1e-3, theirs - (time.monotonic() - start)))


def _map_inline(fn: Callable[..., Any], items: Iterable[Any], timeout_s: float,
                on_failure: OnFailure | None) -> Iterator[Any]:
    for item in items:
        try:
            with time_limit(timeout_s):
                result = fn(item)
        except Deadline:
            result = failed(on_failure, item, f"ran past its limit of {timeout_s:g} s and was stopped")
        yield result


# ---------------------------------------------------------------------------- worker processes


def _worker_main(conn: Connection, parent_pid: int, cpus: float) -> None:
    die_with_parent(parent_pid)
    set_task_cpus(cpus)  # this worker's share of the machine (`task_cpus`: e.g. torch threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the parent decides
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        fn, item = task
        # Times are CLOCK_MONOTONIC (one clock for every process on Linux): the parent judges the limit
        # by when the task really started and ended, however late it reads the pipe.
        conn.send(("started", time.monotonic()))
        try:
            reply = ("ok", fn(item))
        except BaseException as exc:  # noqa: BLE001 - every failure goes back to the parent
            reply = ("error", _portable(exc, traceback.format_exc()))
        try:
            conn.send((*reply, time.monotonic()))
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            conn.send(("error", RuntimeError(f"the result of a task cannot be sent back: {exc}"), time.monotonic()))


def _portable(exc: BaseException, tb: str) -> BaseException:
    """`exc` with the worker's traceback as a note, if it survives pickling (an OSError keeps its errno,
    so the CLI can name a full disk), else a RuntimeError that says what it was."""
    try:
        exc.add_note(f"raised in a worker process:\n{tb}")
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - any unpicklable exception
        return RuntimeError(f"{type(exc).__name__}: {exc}\n{tb}")


class _Worker:
    """One worker process, its pipe, and the task it holds."""

    def __init__(self, ctx: Any, cpus: float):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, os.getpid(), cpus), daemon=True,
                                name="ltdata-worker")
        self.proc.start()
        child.close()
        self.index, self.item = -1, None  # the task it holds: its position in the input, the item
        self.busy = False
        self.deadline = float("inf")  # monotonic

    def give(self, fn: Callable[..., Any], index: int, item: Any, timeout_s: float) -> None:
        self.index, self.item, self.busy = index, item, True
        self.deadline = time.monotonic() + timeout_s + STARTUP_GRACE_S if timeout_s > 0 else float("inf")
        try:
            self.conn.send((fn, item))
        except OSError:
            pass  # the worker is gone: `poll` reports the item as failed

    def poll(self, timeout_s: float) -> tuple[str, Any] | None:
        """("ok", result), ("error", exc), ("failed", why), or None while the task runs."""
        while self.conn.poll():
            try:
                kind, value, *ended = self.conn.recv()
            except (EOFError, OSError):
                break  # the worker died; its exit is seen below
            if kind == "started":
                self.deadline = value + timeout_s if timeout_s > 0 else float("inf")
                continue
            if ended and ended[0] > self.deadline:  # finished, but past its limit: as if stopped in time
                return "failed", f"ran past its limit of {timeout_s:g} s and was stopped"
            return kind, value
        if not self.proc.is_alive():
            return "failed", f"lost its worker process (exit code {self.proc.exitcode})"
        if time.monotonic() >= self.deadline:
            return "failed", f"ran past its limit of {timeout_s:g} s and was stopped"
        return None

    def wait_s(self) -> float | None:
        left = self.deadline - time.monotonic()
        return None if left == float("inf") else max(0.0, left)

    def stop(self, *, kill: bool) -> None:
        if kill:
            self.proc.kill()
        else:
            try:
                self.conn.send(None)
            except OSError:
                pass
        self.proc.join(SHUTDOWN_WAIT_S)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()
        self.conn.close()


class _Pool:
    """Worker processes, started as items need them, each holding one task at a time."""

    def __init__(self, ctx: Any, fn: Callable[..., Any], n: int, timeout_s: float, on_failure: OnFailure | None):
        self.ctx, self.fn, self.n, self.timeout_s, self.on_failure = ctx, fn, n, timeout_s, on_failure
        self.workers: list[_Worker] = []

    def run(self, items: Iterator[Any], ordered: bool, lookahead: int) -> Iterator[Any]:
        """Results in completion order, or (`ordered`) in input order with at most `lookahead` items
        handed out beyond the oldest result not yet yielded."""
        numbered = enumerate(items)
        done: dict[int, Any] = {}
        taken = emitted = 0
        exhausted = False
        graceful = True
        try:
            while True:
                while not exhausted and (not ordered or taken < emitted + lookahead) and self._free_slot():
                    nxt = next(numbered, None)
                    if nxt is None:
                        exhausted = True
                        break
                    self._idle().give(self.fn, *nxt, self.timeout_s)
                    taken += 1
                if not any(w.busy for w in self.workers):
                    return
                finished = self._collect()
                if not ordered:
                    yield from (value for _, value in finished)
                    continue
                done.update(finished)
                while emitted in done:
                    yield done.pop(emitted)
                    emitted += 1
        except (KeyboardInterrupt, SystemExit):
            graceful = False
            raise
        finally:
            _shutdown(self.workers, self.timeout_s, graceful)

    def _free_slot(self) -> bool:
        return len(self.workers) < self.n or any(not w.busy for w in self.workers)

    def _idle(self) -> _Worker:
        """A worker without a task; a new one while fewer than n run (call only when `_free_slot`)."""
        for w in self.workers:
            if not w.busy:
                return w
        self.workers.append(_Worker(self.ctx, max(1, (os.cpu_count() or 1) // self.n)))
        return self.workers[-1]

    def _collect(self) -> list[tuple[int, Any]]:
        """Wait for at least one busy worker to finish (or fail); its (index, result)."""
        busy = [w for w in self.workers if w.busy]
        waits = [t for t in (w.wait_s() for w in busy) if t is not None]
        wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], min(waits) if waits else None)
        out = []
        for w in list(self.workers):
            outcome = w.poll(self.timeout_s) if w.busy else None
            if outcome is None:
                continue
            kind, value = outcome
            w.busy = False
            if kind == "error":
                raise value
            if kind == "failed":  # stopped for good; `_idle` starts a fresh worker if more items come
                w.stop(kill=True)
                self.workers.remove(w)
                value = failed(self.on_failure, w.item, value)
            out.append((w.index, value))
        return out


def _shutdown(workers: list[_Worker], timeout_s: float, graceful: bool) -> None:
    """Stop every worker; gracefully, a busy one first finishes its task (within its limit): the
    stage's writes are atomic either way, but a finished episode need not be redone."""
    try:
        for w in workers:
            if graceful and w.busy:
                outcome = w.poll(timeout_s)
                while outcome is None:
                    wait([w.conn, w.proc.sentinel], w.wait_s())
                    outcome = w.poll(timeout_s)
                w.busy = outcome[0] == "failed"  # still running past its limit
            w.stop(kill=not graceful or w.busy)
    except BaseException:
        for w in workers:
            if w.proc.is_alive():
                w.proc.kill()
        raise
