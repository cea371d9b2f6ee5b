"""An exclusive lock on an output (a store, a dataset directory): one writer at a time.

The lock is a file ``<dir>/.lock`` (or ``<path>.lock`` beside a path that is not a directory yet)
created with O_EXCL and holding the owner's pid, host and start time. A second writer is refused
with a message naming the owner. A lock whose owner is gone (same host, pid not alive) is stale and
taken over; a lock from another host is never broken automatically (the message says how).
"""

from __future__ import annotations

import json
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import OutputError

LOCK_NAME = ".lock"


class LockedError(OutputError):
    """Another live process holds the lock."""


def lock_path_for(target: str | Path, beside: bool = False) -> Path:
    """Where the lock of `target` lives: inside it when it is a directory, else (or with `beside`:
    for an output replaced whole by a rename, like a published dataset) beside it."""
    target = Path(target)
    return target / LOCK_NAME if target.is_dir() and not beside else target.with_name(f".{target.name}{LOCK_NAME}")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _owner(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
        return data if isinstance(data, dict) else None
    except (OSError, ValueError):
        return None


def _is_stale(owner: dict | None) -> bool:
    if owner is None:
        return True  # unreadable: a writer died between create and write, or garbage
    if owner.get("host") != socket.gethostname():
        return False
    pid = owner.get("pid")
    return not isinstance(pid, int) or not _pid_alive(pid)


@contextmanager
def exclusive_lock(target: str | Path, what: str, *, beside: bool = False) -> Iterator[Path]:
    """Hold the lock of `target` (e.g. a store root) for the duration of the block."""
    path = lock_path_for(target, beside)
    path.parent.mkdir(parents=True, exist_ok=True)
    me = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _owner(path)
            if _is_stale(owner):
                path.unlink(missing_ok=True)
                continue
            raise LockedError(
                f"{target}: {what} is in use by pid {owner.get('pid')} on {owner.get('host')} "
                f"(since {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(owner.get('since', 0)))}); "
                f"wait for it to finish, or remove {path} if that process is gone"
            ) from None
        with os.fdopen(fd, "w") as fh:
            json.dump(me, fh)
        break
    else:  # pragma: no cover - someone recreated it between our unlink and create twice
        raise LockedError(f"{target}: {what} is being locked by another process; try again")
    try:
        yield path
    finally:
        if _owner(path) == me:
            path.unlink(missing_ok=True)
