"""`start_child`: a spawned daemon process on a pipe that outlives the thread that started it and
ends with its parent (ltdata/executor/process.py)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from ltdata.executor import start_child

REPO = Path(__file__).resolve().parents[2]


def _echo(conn, prefix: str) -> None:
    conn.send(("pid", os.getpid()))
    while True:
        msg = conn.recv()
        if msg is None:
            return
        conn.send(prefix + msg)


def _idle(conn) -> None:
    conn.send(os.getpid())
    while True:  # never reads the pipe: only the parent watch can end it
        time.sleep(0.1)


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    with open(f"/proc/{pid}/stat") as f:  # a zombie waiting for its reaper counts as gone
        return f.read().rsplit(")", 1)[1].split()[0] == "Z"


def test_child_talks_over_the_pipe_and_outlives_its_starting_thread():
    started = {}

    def start() -> None:  # as a session starts a simulated world: start, wait until it is up, end
        started["proc"], started["conn"] = start_child(_echo, "> ", name="echo-test")
        started["hello"] = started["conn"].recv()

    starter = threading.Thread(target=start)
    starter.start()
    starter.join()
    proc, conn = started["proc"], started["conn"]
    try:
        assert proc.name == "echo-test" and proc.daemon
        assert started["hello"] == ("pid", proc.pid)
        time.sleep(1.0)  # Linux's PR_SET_PDEATHSIG would have killed it when `starter` ended
        conn.send("hello")
        assert conn.poll(30) and conn.recv() == "> hello"
        conn.send(None)
        proc.join(30)
        assert proc.exitcode == 0
    finally:
        if proc.is_alive():
            proc.kill()
        conn.close()


def test_child_ends_when_its_parent_is_killed(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(
        "import sys, time\n"
        "from ltdata.executor import start_child\n"
        "from tests.executor.test_executor_process import _idle\n"
        "if __name__ == '__main__':\n"
        "    proc, conn = start_child(_idle, name='idle-test')\n"
        "    print(conn.recv(), flush=True)\n"
        "    time.sleep(600)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True, cwd=REPO, env=env)
    try:
        child = int(parent.stdout.readline())
        assert not _gone(child)
        parent.kill()
        parent.wait(30)
        for _ in range(300):  # the watch polls every 0.5 s
            if _gone(child):
                break
            time.sleep(0.1)
        assert _gone(child), f"child {child} outlived its parent"
    finally:
        parent.kill()
        parent.stdout.close()
