"""A child process that is not a pool worker: one long-lived process owning one resource (a simulated
robot's world, `ltdata/robot/sim_arm.py`) that talks to its parent over a pipe. Like the workers of
`LocalExecutor` it is spawned (a child forked from a parent holding torch or PyBullet state can
hang) and ends when its parent does, even when the parent is killed with -9: by the parent watch of
`die_with_parent`, not its PR_SET_PDEATHSIG, which Linux fires when the *thread* that started the
child ends (a session starts its worlds from short-lived threads, one per robot)."""

from __future__ import annotations

import multiprocessing
import os
import threading
from collections.abc import Callable
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any

from .local import _watch_parent


def start_child(target: Callable[..., None], *args: Any, name: str) -> tuple[BaseProcess, Connection]:
    """Run ``target(conn, *args)`` in a new daemon process called `name`; returns the process and
    the parent's end of the duplex pipe whose other end is `conn`. `target` and `args` must pickle."""
    ctx = multiprocessing.get_context("spawn")
    parent_end, child_end = ctx.Pipe()
    proc = ctx.Process(target=_child_main, args=(os.getpid(), target, child_end, args), name=name, daemon=True)
    proc.start()
    child_end.close()  # the child holds its own copy: EOF reaches the parent when the child ends
    return proc, parent_end


def _child_main(parent_pid: int, target: Callable[..., None], conn: Connection, args: tuple[Any, ...]) -> None:
    if os.getppid() != parent_pid:  # the parent ended before this process got here
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), name="ltdata-parent-watch", daemon=True).start()
    target(conn, *args)
