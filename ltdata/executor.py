"""Where per-episode work runs. Stages hand pure functions of (inputs, config) to an executor and
merge the results themselves, so a distributed engine (e.g. Ray) can plug in behind this interface.

`LocalExecutor` runs one worker in-process and more in spawned worker processes of its own. Those
workers die with their parent (`die_with_parent`, also usable as any pool's initializer), and a
task that runs past its time limit, or whose worker dies, is stopped and reported through the
stage's `on_failure` while the other tasks go on.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from collections import deque
from contextlib import contextmanager
from multiprocessing.connection import Connection, wait
from typing import Any, Callable, Iterable, Iterator, Protocol

from .errors import EXIT_FAILURE, LtdataError

PR_SET_PDEATHSIG = 1  # linux/prctl.h
PARENT_POLL_S = 0.5  # the fallback watch's period
STARTUP_GRACE_S = 120.0  # a fresh worker's import time, on top of the task's own limit
SHUTDOWN_WAIT_S = 5.0

OnFailure = Callable[[Any, str], Any]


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


def die_with_parent(parent_pid: int | None = None) -> None:
    """Worker initializer: end this process when its parent ends, even by ``kill -9``.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``; everywhere: a daemon thread that exits when the
    parent pid changes (the fallback, which also catches a parent that died before prctl ran).
    For a pool: ``ProcessPoolExecutor(..., initializer=die_with_parent, initargs=(os.getpid(),))``.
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


class LocalExecutor:
    """In-process for one worker, spawned worker processes for more."""

    def __init__(self, workers: int = 1):
        self.workers = max(1, int(workers))

    def map_unordered(self, fn: Callable[..., Any], items: Iterable[Any], *, timeout_s: float = 0.0,
                      on_failure: OnFailure | None = None) -> Iterator[Any]:
        items = list(items)
        if self.workers == 1 or len(items) <= 1:
            yield from _map_inline(fn, items, timeout_s, on_failure)
        else:
            yield from _map_workers(fn, items, min(self.workers, len(items)), timeout_s, on_failure)


# ---------------------------------------------------------------------------- in-process


class _Deadline(BaseException):
    """Raised by the alarm inside an in-process task (a BaseException: `except Exception` cannot swallow it)."""


@contextmanager
def _alarm(seconds: float) -> Iterator[None]:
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
        raise _Deadline()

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


def _failed(on_failure: OnFailure | None, item: Any, why: str) -> Any:
    if on_failure is None:
        raise WorkerLost(f"a task {why}")
    return on_failure(item, why)


def _map_inline(fn: Callable[..., Any], items: list[Any], timeout_s: float,
                on_failure: OnFailure | None) -> Iterator[Any]:
    for item in items:
        try:
            with _alarm(timeout_s):
                result = fn(item)
        except _Deadline:
            result = _failed(on_failure, item, f"ran past its limit of {timeout_s:g} s and was stopped")
        yield result


# ---------------------------------------------------------------------------- worker processes


def _worker_main(conn: Connection, parent_pid: int) -> None:
    die_with_parent(parent_pid)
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

    def __init__(self, ctx: Any):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, os.getpid()), daemon=True, name="ltdata-worker")
        self.proc.start()
        child.close()
        self.item: Any = None
        self.busy = False
        self.deadline = float("inf")  # monotonic

    def give(self, fn: Callable[..., Any], item: Any, timeout_s: float) -> None:
        self.item, self.busy = item, True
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


def _map_workers(fn: Callable[..., Any], items: list[Any], n: int, timeout_s: float,
                 on_failure: OnFailure | None) -> Iterator[Any]:
    ctx = multiprocessing.get_context("spawn")
    queue = deque(items)
    workers = [_Worker(ctx) for _ in range(n)]
    graceful = True
    try:
        for w in workers:
            w.give(fn, queue.popleft(), timeout_s)
        while any(w.busy for w in workers):
            busy = [w for w in workers if w.busy]
            waits = [t for t in (w.wait_s() for w in busy) if t is not None]
            wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], min(waits) if waits else None)
            done = []
            for i, w in enumerate(workers):
                outcome = w.poll(timeout_s) if w.busy else None
                if outcome is None:
                    continue
                kind, value = outcome
                w.busy = False
                if kind == "error":
                    raise value
                if kind == "failed":
                    w.stop(kill=True)
                    if queue:
                        workers[i] = _Worker(ctx)
                    value = _failed(on_failure, w.item, value)
                done.append(value)
                if queue:
                    workers[i].give(fn, queue.popleft(), timeout_s)
            yield from done
    except (KeyboardInterrupt, SystemExit):
        graceful = False
        raise
    finally:
        _shutdown(workers, timeout_s, graceful)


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
