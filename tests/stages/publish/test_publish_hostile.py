"""publish on hostile stores and outputs: non-finite values, names that become paths, two writers, kill -9,
crafted work folders, unwritable outputs. Each is a reject or a one-line refusal; nothing else changes."""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.formats import lerobot as lerobot_fmt
from ltdata.locks import LockedError, exclusive_lock
from ltdata.stages.publish import publish, split_of
from ltdata.store import Store, hash_file
from tests.support.pipelines import small_pipeline

from .test_publish_lerobot_interop import copy_store, overlapping_spans, store  # noqa: F401

LTDATA = str(Path(sys.executable).with_name("ltdata"))


def _tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hash_file(p) for p in sorted(root.rglob("*")) if p.is_file()}


def _meta_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.suffix in (".parquet", ".json")}


def _set_step(st: Store, eid: str, column: str, run: int, step: int, dim: int, value: float) -> None:
    """Overwrite one value of a store episode's steps table (what a bad robot log leaves after ingest)."""
    path = st.steps_path(eid)
    t = pq.read_table(path)
    row = int(np.flatnonzero((t.column("run").to_numpy() == run) & (t.column("step").to_numpy() == step))[0])
    col = t.column(column).combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float64).copy()
        flat[row * col.type.list_size + dim] = value
        new = pa.FixedSizeListArray.from_arrays(pa.array(flat, col.type.value_type), col.type.list_size)
    else:
        flat = col.to_numpy(zero_copy_only=False).astype(np.float64).copy()
        flat[row] = value
        new = pa.array(flat, col.type)
    pq.write_table(t.set_column(t.schema.get_field_index(column), t.schema.field(column), new), path)


def _no_constant(name: str):
    raise AssertionError(f"stats.json holds {name}")


# ---------------------------------------------------------------------------- values


def _covering(st: Store, eid: str, run: int, step: int) -> set[str]:
    return {s["segment_id"] for s in st.segments().to_pylist()
            if s["episode_id"] == eid and s["run"] == run and s["first_step"] <= step <= s["last_step"]}


def test_non_finite_values_never_reach_a_dataset(store, tmp_path):  # noqa: F811
    st = copy_store(store, tmp_path / "store")
    e0, e1, e2 = st.episode_ids()
    runs = st.runs().to_pylist()
    run = {e: next(r["run"] for r in runs if r["episode_id"] == e and r["n_steps"] > 20) for e in (e0, e1, e2)}
    _set_step(st, e0, "action", run[e0], 2, 0, 1e39)  # one segment holds step 2 (float32 would make it inf)
    _set_step(st, e1, "effector_translation", run[e1], 5, 1, math.nan)  # both overlapping segments hold step 5
    _set_step(st, e2, "action", run[e2], 20, 1, math.inf)  # no segment holds step 20
    untouched = _tree_hashes(st.root / "episodes" / e2)
    report = publish(st.root, tmp_path / "ds", small_pipeline())
    spans = overlapping_spans(st)
    bad = {r.record: r for r in report.rejects}
    want = _covering(st, e0, run[e0], 2) | _covering(st, e1, run[e1], 5)
    assert len(want) == 3 and not _covering(st, e2, run[e2], 20)
    assert set(bad) == want and {r.reason for r in report.rejects} == {"non_finite"}
    assert "action[0] = 1e+39 at step 2" in bad[next(iter(_covering(st, e0, run[e0], 2)))].message
    assert report.episodes == len(spans) - 3
    stats_text = (tmp_path / "ds" / lerobot_fmt.STATS_PATH).read_text()
    json.loads(stats_text, parse_constant=_no_constant)  # no NaN / Infinity / -Infinity anywhere
    assert lerobot_fmt.validate(tmp_path / "ds") == []
    assert _tree_hashes(st.root / "episodes" / e2) == untouched
    one = copy_store(store, tmp_path / "store_one_bad")  # --layout collect: the whole run holding the value goes
    _set_step(one, e0, "action", run[e0], 2, 0, 1e39)
    collect = publish(one.root, tmp_path / "collect", small_pipeline(**{"publish.layout": "collect"}))
    assert [(r.record, r.reason) for r in collect.rejects] == [(f"{e0}:run{run[e0]}", "non_finite")]
    assert collect.episodes == one.runs().num_rows - 1
    with pytest.raises(Exception, match="non_finite"):
        publish(st.root, tmp_path / "strict", small_pipeline(), strict=True)
    assert not (tmp_path / "strict").exists()


def test_write_stats_refuses_non_finite(tmp_path):
    with pytest.raises(Exception, match="not finite"):
        lerobot_fmt.write_stats(tmp_path, {"action": {"mean": np.array([0.0, np.inf])}})
    assert not (tmp_path / lerobot_fmt.STATS_PATH).exists()


# ---------------------------------------------------------------------------- names that become paths


@pytest.mark.parametrize("setting", ["rlds.name=../../x", "rlds.name=/tmp/abs", "rlds.version=../1.0.0",
                                     "rlds.name=Bad-Name"])
def test_rlds_dataset_names_that_leave_the_output_are_refused(store, tmp_path, setting):  # noqa: F811
    out = tmp_path / "deep" / "er" / "out"
    result = CliRunner().invoke(app, ["publish", str(store.root), "--out", str(out), "--format", "rlds",
                                      "--set", setting])
    assert result.exit_code == 2, result.output
    assert "[rlds]" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "deep").exists() and not (tmp_path / "x").exists() and not Path("/tmp/abs").exists()


def test_unsafe_camera_name_and_episode_id_in_a_store(store, tmp_path):  # noqa: F811
    st = copy_store(store, tmp_path / "store")
    eps = pq.read_table(st.root / "episodes.parquet")
    cams = pa.array([["../../pwned"]] * eps.num_rows, eps.schema.field("cameras").type)
    pq.write_table(eps.set_column(eps.schema.get_field_index("cameras"), "cameras", cams), st.root / "episodes.parquet")
    result = CliRunner().invoke(app, ["publish", str(st.root), "--out", str(tmp_path / "ds")])
    assert result.exit_code == 3 and "camera name" in result.output, result.output
    assert not (tmp_path / "ds").exists() and not (tmp_path / "pwned").exists()

    st = copy_store(store, tmp_path / "store2")  # an old store whose episode id breaks the id rule
    victim = st.episode_ids()[1]
    for name in ("episodes.parquet", "runs.parquet", "segments.parquet"):
        t = pq.read_table(st.root / name)
        ids = pa.array([".." if e == victim else e for e in t.column("episode_id").to_pylist()], pa.string())
        pq.write_table(t.set_column(t.schema.get_field_index("episode_id"), "episode_id", ids), st.root / name)
    report = publish(st.root, tmp_path / "ds2", small_pipeline())
    n_victim = sum(s[0] == victim for s in overlapping_spans(store))
    assert [r.reason for r in report.rejects] == ["invalid_id"] * n_victim
    assert report.episodes == len(overlapping_spans(store)) - n_victim
    assert lerobot_fmt.validate(tmp_path / "ds2") == []


# ---------------------------------------------------------------------------- one writer per output


def _publish_child(store_root: str, out: str) -> None:
    publish(store_root, out, small_pipeline())


def test_two_concurrent_publishes_into_one_out(store, tmp_path):  # noqa: F811
    out = tmp_path / "ds"
    before = _tree_hashes(store.root)
    child = multiprocessing.get_context("spawn").Process(target=_publish_child, args=(str(store.root), str(out)))
    child.start()
    pieces = tmp_path / ".ds.partial" / "pieces"
    deadline = time.time() + 25
    while time.time() < deadline and not (pieces.exists() and (tmp_path / ".ds.lock").exists()):
        time.sleep(0.02)
    assert (tmp_path / ".ds.lock").exists(), "the first publish never took the lock"
    result = CliRunner().invoke(app, ["publish", str(store.root), "--out", str(out)])
    child.join(60)
    assert child.exitcode == 0
    assert result.exit_code == 1, result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "dataset is in use by pid" in lines[0] and str(child.pid) in lines[0], result.output
    assert lerobot_fmt.validate(out) == []
    info = lerobot_fmt.read_info(out)
    assert info["total_frames"] == lerobot_fmt.read_data(out).num_rows
    assert info["total_episodes"] == len(overlapping_spans(store))
    publish(store.root, tmp_path / "clean", small_pipeline())
    assert _meta_bytes(out) == _meta_bytes(tmp_path / "clean")  # the first publish's dataset is whole
    assert not (tmp_path / ".ds.lock").exists()
    after = _tree_hashes(store.root)
    after.pop("rejects.jsonl", None), before.pop("rejects.jsonl", None)
    assert after == before
    with exclusive_lock(out, "dataset", beside=True), pytest.raises(LockedError):
        publish(store.root, out, small_pipeline())


# ---------------------------------------------------------------------------- workers die with their parent


def _children(pid: int) -> set[int]:
    found = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.add(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _kill_parent_and_wait(proc: subprocess.Popen, ready: callable) -> None:
    deadline = time.time() + 45  # a deadline, not the usual wait (1-12 s: spawned workers import TensorFlow)
    workers: set[int] = set()
    while time.time() < deadline and (len(workers) < 2 or not ready()):
        workers = _children(proc.pid)
        time.sleep(0.05)
    assert len(workers) >= 2 and ready(), f"no running workers to orphan ({workers})"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.1)
    left = [w for w in workers if _alive(w)]
    for w in left:  # never leave them behind, even when the test fails
        os.kill(w, signal.SIGKILL)
    assert not left, f"workers {left} outlived their killed parent"


def test_kill_9_of_a_publish_parent_leaves_no_live_worker(store, tmp_path):  # noqa: F811
    proc = subprocess.Popen([LTDATA, "publish", str(store.root), "--out", str(tmp_path / "ds"), "--workers", "2"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _kill_parent_and_wait(proc, lambda: (tmp_path / ".ds.partial" / "pieces").exists())
    assert not (tmp_path / "ds").exists()


RLDS_WRITER = """
import sys, time
import numpy as np
from ltdata import schema
from ltdata.formats import rlds

def build(i):
    time.sleep(0.3)
    return rlds.RldsEpisode("train", {"rgb": np.zeros((2, 8, 8, 3), np.uint8)},
                            {f.store: np.zeros((2, 2)) for f in schema.VECTOR_FEATURES}, ["go", "go"], True)

if __name__ == "__main__":
    spec = rlds.RldsSpec("kill_test", "1.0.0", 8, 8, ("rgb",), 5.0, variant="array_record")
    rlds.write_dataset(sys.argv[1], spec, range(200), build, workers=2)
"""


def test_kill_9_of_an_rlds_writer_leaves_no_live_worker(tmp_path):
    script = tmp_path / "writer.py"
    script.write_text(RLDS_WRITER)
    pieces = tmp_path / "out" / "kill_test" / "1.0.0" / ".pieces"
    proc = subprocess.Popen([sys.executable, str(script), str(tmp_path / "out")], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    _kill_parent_and_wait(proc, lambda: pieces.exists() and any(pieces.iterdir()))


class _FirstWorkerDies:
    """The executor contract (ltdata/executor/local.py) when a worker process dies: `on_failure(item, why)`
    for its item."""

    def map_unordered(self, fn, items, *, timeout_s=0.0, on_failure=None):
        for i, item in enumerate(items):
            yield on_failure(item, "lost its worker process (exit code -9)") if i == 0 else fn(item)

    def map_ordered(self, fn, items, *, timeout_s=0.0, on_failure=None, lookahead=0):
        yield from self.map_unordered(fn, items, timeout_s=timeout_s, on_failure=on_failure)

    def check_paths(self, readable=(), writable=()):
        """One machine: every path is where the stage sees it."""


def test_a_lost_worker_rejects_its_store_episode_and_the_rest_is_published(store, tmp_path):  # noqa: F811
    report = publish(store.root, tmp_path / "ds", small_pipeline(), executor=_FirstWorkerDies())
    lost = {r.record.split(" ")[0] for r in report.rejects}
    assert {r.reason for r in report.rejects} == {"timeout"} and "lost its worker" in report.rejects[0].message
    share = small_pipeline().publish.validation_share
    first = min({s[0] for s in overlapping_spans(store)}, key=lambda e: (split_of(e, share) != "train", e))  # 1st task
    assert lost == {s["segment_id"] for s in store.segments().to_pylist() if s["episode_id"] == first}
    assert report.episodes == len(overlapping_spans(store)) - len(lost) and lerobot_fmt.validate(tmp_path / "ds") == []


# ---------------------------------------------------------------------------- the work folder is data, never code


class _Exploit:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_crafted_work_folder_files_are_never_executed(store, tmp_path):  # noqa: F811
    import pickle

    out = tmp_path / "ds"
    marker = tmp_path / "pwned"
    pieces = tmp_path / ".ds.partial" / "pieces"
    for eid in store.episode_ids():
        (pieces / eid).mkdir(parents=True)
        (pieces / eid / "result.pkl").write_bytes(pickle.dumps(_Exploit(str(marker))))
    (pieces / store.episode_ids()[0] / "result.json").write_text('{"version": 1, "fingerprint": "x"')  # truncated
    (pieces / store.episode_ids()[1] / "result.json").write_text("[1, 2, 3]")
    report = publish(store.root, out, small_pipeline())
    assert not marker.exists()
    assert report.resumed_sources == 0 and report.episodes == len(overlapping_spans(store))
    assert lerobot_fmt.validate(out) == []


def test_resume_reads_json_and_parquet_pieces(store, tmp_path):  # noqa: F811
    from ltdata.stages.publish_worker import RESULT_FILE, VECTORS_FILE

    st = copy_store(store, tmp_path / "store")
    victim = st.episode_ids()[2]
    meta_path = st.episode_dir(victim) / "episode.json"
    meta = json.loads(meta_path.read_text())
    good_source = meta["cameras"]["main"]["source"]["path"]
    meta["cameras"]["main"]["source"]["path"] = str(tmp_path / "gone.mp4")
    meta_path.write_text(json.dumps(meta))
    first = publish(st.root, tmp_path / "ds", small_pipeline())  # one store episode rejected: the rest is kept
    assert {r.reason for r in first.rejects} == {"missing_file"}
    work = tmp_path / ".ds.partial" / "pieces"
    assert not work.exists()
    # a killed publish leaves result.json + vectors.parquet per finished store episode (never a pickle)
    child = multiprocessing.get_context("spawn").Process(target=_publish_child,
                                                         args=(str(st.root), str(tmp_path / "d2")))
    child.start()
    deadline = time.time() + 25
    while time.time() < deadline and not list((tmp_path / ".d2.partial").glob(f"pieces/*/{RESULT_FILE}")):
        time.sleep(0.02)
    child.kill()
    child.join()
    done = list((tmp_path / ".d2.partial").glob(f"pieces/*/{RESULT_FILE}"))
    assert done and all((p.parent / VECTORS_FILE).exists() for p in done)
    assert not list((tmp_path / ".d2.partial").rglob("*.pkl"))
    meta["cameras"]["main"]["source"]["path"] = good_source
    meta_path.write_text(json.dumps(meta))
    again = publish(st.root, tmp_path / "d2", small_pipeline())
    assert again.resumed_sources >= 1 and lerobot_fmt.validate(tmp_path / "d2") == []


# ---------------------------------------------------------------------------- outputs that cannot be written


def test_out_naming_a_file_is_one_line(store, tmp_path):  # noqa: F811
    target = tmp_path / "a_file"
    target.write_text("keep me")
    for cmd in (["publish", str(store.root), "--out", str(target)],
                ["publish", str(store.root), "--out", str(target / "ds")]):
        result = CliRunner().invoke(app, cmd)
        assert result.exit_code == 1, result.output
        assert len([ln for ln in result.output.splitlines() if ln.strip()]) == 1 and "Traceback" not in result.output
    assert target.read_text() == "keep me"


def _in_private_mount(options: str, command: list[str]) -> subprocess.CompletedProcess:
    """Run `command` with MNT mounted as a tmpfs (mount options `options`) seen by it alone."""
    script = 'mount -t tmpfs -o "$0" tmpfs "$1" && shift && exec "$@"'
    return subprocess.run(["unshare", "-m", "sh", "-c", script, options, *command], capture_output=True, text=True,
                          timeout=120)


def _can_mount() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs tmpfs /mnt"], capture_output=True)
    return probe.returncode == 0


@pytest.mark.skipif(not _can_mount(), reason="needs unshare + mount (root or user namespaces) for a real ENOSPC/EROFS")
@pytest.mark.parametrize("options, words", [("size=96k", "no space left"), ("ro", "read-only")])
def test_disk_full_and_read_only_output_are_one_line(store, tmp_path, options, words):  # noqa: F811
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    before = _tree_hashes(store.root)
    proc = _in_private_mount(options, [str(mnt), LTDATA, "publish", str(store.root), "--out", str(mnt / "ds")])
    assert proc.returncode == 1, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and words in lines[0].lower() and "Traceback" not in proc.stderr, proc.stderr
    assert _tree_hashes(store.root) == before
