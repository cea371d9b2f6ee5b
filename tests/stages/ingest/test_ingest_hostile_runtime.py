"""Ingest's process and output guards: the store lock, workers that die with their parent, per-episode
time limits, and outputs that cannot be written (a file as --out, a read-only place, a full disk)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ltdata.executor import LocalExecutor, WorkerLost
from ltdata.locks import LockedError, exclusive_lock
from ltdata.stages.ingest import ingest
from ltdata.store import Store
from tests.support.pipelines import small_pipeline
from tests.support.procs import alive, children

from .ingest_hostile_support import KEPT, assert_kept, kept_digest


def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "40"}
    return subprocess.run([sys.executable, "-m", "ltdata_cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def one_error_line(proc: subprocess.CompletedProcess) -> str:
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, proc.stderr
    return lines[0]


# ---------------------------------------------------------------------------- the store lock


def test_a_second_writer_is_refused(make_episode, store, tmp_path):
    make_episode("new", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    before = kept_digest(store)
    with exclusive_lock(store, "store"):  # another ingest (or relabel-join) is writing this store
        with pytest.raises(LockedError, match=f"in use by pid {os.getpid()}"):
            ingest(tmp_path / "raw_b", store, small_pipeline(), qa_plots=False)
        proc = cli("ingest", str(tmp_path / "raw_b"), "--out", str(store), "--no-qa")
    assert proc.returncode == 1
    assert "store is in use by pid" in one_error_line(proc)
    assert_kept(store, before)
    assert "new" not in Store.open(store).episode_ids()
    report = ingest(tmp_path / "raw_b", store, small_pipeline(), qa_plots=False)  # the lock is free again
    assert report.episodes == 1 and not (store / ".lock").exists()


def test_a_stale_lock_is_taken_over(make_episode, store, tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (store / ".lock").write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(), "since": 0}))
    make_episode("new", raw_dir=tmp_path / "raw_b", duration_s=3.0)
    report = ingest(tmp_path / "raw_b", store, small_pipeline(), qa_plots=False)
    assert report.episodes == 1 and not (store / ".lock").exists()


# ---------------------------------------------------------------------------- workers


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_the_parent_leaves_no_live_worker(make_episode, tmp_path):
    raw = tmp_path / "raw"
    for i in range(4):
        make_episode(f"e{i}", raw_dir=raw, duration_s=3.0, seed=i)
    cmd = [sys.executable, "-m", "ltdata_cli.main", "ingest", str(raw), "--out", str(tmp_path / "store"), "-j", "2"]
    parent = subprocess.Popen(cmd + ["--no-qa"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    deadline = time.monotonic() + 60
    while len(workers) < 2 and parent.poll() is None and time.monotonic() < deadline:
        workers = [pid for pid, cmd in children(parent.pid).items() if "spawn_main" in cmd]
        time.sleep(0.02)
    assert len(workers) == 2, "the ingest finished before its workers were seen"
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [pid for pid in workers if alive(pid)]
    # the dead parent's lock is stale: a re-run takes it over and finishes the batch
    report = ingest(raw, tmp_path / "store", small_pipeline(), qa_plots=False)
    assert report.episodes == 4


def _hang_on(item: str) -> str:
    if item == "hang":
        time.sleep(600)
    if item == "crash":
        os._exit(3)
    return item.upper()


def test_a_task_past_its_time_limit_or_losing_its_worker_is_reported_and_the_rest_go_on():
    items = ["a", "hang", "b", "crash", "c"]
    out = list(LocalExecutor(2).map_unordered(_hang_on, items, timeout_s=2.0, on_failure=lambda item, why: (item, why)))
    done = sorted(x for x in out if isinstance(x, str))
    failed = dict(x for x in out if isinstance(x, tuple))
    assert done == ["A", "B", "C"]
    assert "ran past its limit of 2 s" in failed["hang"] and "exit code 3" in failed["crash"]
    with pytest.raises(WorkerLost, match="ran past its limit"):
        list(LocalExecutor(1).map_unordered(_hang_on, ["hang"], timeout_s=0.5))


@pytest.mark.parametrize("workers", [1, 2])
def test_an_episode_past_its_time_limit_is_a_timeout_reject(workers, make_episode, store, tmp_path):
    raw = tmp_path / "raw_b"
    for eid in ("t1", "t2"):
        make_episode(eid, raw_dir=raw, duration_s=3.0)
    before = kept_digest(store)
    pipe = small_pipeline(**{"inputs.episode_timeout_s": 0.001})  # no episode finishes in a millisecond
    report = ingest(raw, store, pipe, executor=LocalExecutor(workers), qa_plots=False)
    assert report.episodes == 0
    reasons = sorted((r.reason, Path(r.file).parent.name) for r in report.rejects)
    assert reasons == [("timeout", "t1"), ("timeout", "t2")]
    assert_kept(store, before)
    assert sorted(p.name for p in (store / "episodes").iterdir()) == sorted(KEPT)  # no partial episode left
    report = ingest(raw, store, small_pipeline(), executor=LocalExecutor(workers), qa_plots=False)
    assert report.episodes == 2 and report.resumed == 0


# ---------------------------------------------------------------------------- outputs


def test_out_naming_a_file_is_one_line_and_exit_1(make_episode, tmp_path):
    make_episode("ep", duration_s=3.0)
    (tmp_path / "afile").write_text("not a store")
    proc = cli("ingest", str(tmp_path / "raw"), "--out", str(tmp_path / "afile"))
    assert proc.returncode == 1
    assert "is a file, not a store directory" in one_error_line(proc)
    assert (tmp_path / "afile").read_text() == "not a store"
    proc = cli("ingest", str(tmp_path / "raw"), "--out", str(tmp_path / "afile" / "store"))
    assert proc.returncode == 1 and "cannot create the store directory" in one_error_line(proc)


@pytest.mark.skipif(not os.path.isdir("/sys/kernel"), reason="needs sysfs, which no one (root included) writes into")
def test_read_only_output_is_one_line_and_exit_1(make_episode, tmp_path):
    make_episode("ep", duration_s=3.0)
    proc = cli("ingest", str(tmp_path / "raw"), "--out", "/sys/ltdata-test-store")
    assert proc.returncode == 1
    assert "/sys/ltdata-test-store: cannot create the store directory" in one_error_line(proc)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_disk_full_is_one_line_and_exit_1(make_episode, tmp_path):
    from ltdata_cli.main import app
    from typer.testing import CliRunner

    make_episode("ep", duration_s=3.0)
    out = tmp_path / "store"
    out.mkdir()
    # the store's first write goes to this temporary name: make the kernel answer ENOSPC for it
    (out / f".store.json.tmp-{os.getpid()}").symlink_to("/dev/full")
    result = CliRunner().invoke(app, ["ingest", str(tmp_path / "raw"), "--out", str(out)])
    assert result.exit_code == 1, result.output
    assert "no space left on the device" in result.output and "Traceback" not in result.output
    assert not (out / "store.json").exists() and not (out / ".lock").exists()
