"""One clock for the runner: monotonic nanoseconds for scheduling and stamps (a wall-clock step
never breaks a tick), converted to host epoch time only where a file records it."""

from __future__ import annotations

import time

now_ns = time.monotonic_ns
_EPOCH_OFFSET_NS = time.time_ns() - time.monotonic_ns()


def to_host_ns(mono_ns: int) -> int:
    """A monotonic stamp as host epoch nanoseconds (one fixed offset per process)."""
    return int(mono_ns) + _EPOCH_OFFSET_NS


def sleep_until(deadline_ns: int) -> None:
    """Sleep to a monotonic deadline (coarse sleep, then a short spin for the last ~1 ms)."""
    while True:
        left = deadline_ns - time.monotonic_ns()
        if left <= 0:
            return
        time.sleep(left / 1e9 - 0.001 if left > 2_000_000 else left / 4e9)
