"""Where per-episode work runs. Stages hand pure functions of (inputs, config) to an executor and
merge the results themselves, so a distributed engine (e.g. Ray) can plug in behind this interface."""

from __future__ import annotations

import multiprocessing
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, Callable, Iterable, Iterator, Protocol


class Executor(Protocol):
    def map_unordered(self, fn: Callable[..., Any], items: Iterable[Any]) -> Iterator[Any]:
        """Yield fn(item) for every item, in completion order."""


class LocalExecutor:
    """In-process for one worker, a process pool (spawned workers) for more."""

    def __init__(self, workers: int = 1):
        self.workers = max(1, int(workers))

    def map_unordered(self, fn: Callable[..., Any], items: Iterable[Any]) -> Iterator[Any]:
        items = list(items)
        if self.workers == 1 or len(items) <= 1:
            for item in items:
                yield fn(item)
            return
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(self.workers, len(items)), mp_context=ctx) as pool:
            pending: set[Future] = set()
            queue = iter(items)
            # Keep a bounded number of tasks in flight so results stream back (bounded memory).
            for item in queue:
                pending.add(pool.submit(fn, item))
                if len(pending) >= 2 * self.workers:
                    break
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    yield fut.result()
                    nxt = next(queue, None)
                    if nxt is not None:
                        pending.add(pool.submit(fn, nxt))
