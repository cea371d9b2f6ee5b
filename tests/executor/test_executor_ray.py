"""The Ray executor on a real local Ray instance (one for the whole session): the same bytes as the
local executor with one worker for ingest, publish (both formats), collect and eval, a worker killed
mid-task, worker-side rejects in the report, and paths a worker cannot see refused up front."""

from __future__ import annotations

import hashlib
import itertools
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.errors import InputError
from ltdata.executor import LocalExecutor, TaskResources, task_cpus, task_resources
from ltdata.executor.ray import KillOnce, RayExecutor
from ltdata.formats import lerobot as lerobot_fmt
from ltdata.sim.collect import CollectConfig, collect
from ltdata.stages.ingest import ingest
from ltdata.stages.publish import publish
from tests.support.pipelines import small_pipeline


@pytest.fixture(scope="session")
def ray_executor():
    import ray

    ex = RayExecutor("local", num_cpus=2)
    yield ex
    ray.shutdown()


def _digest(root: Path, skip: tuple[str, ...] = ()) -> dict[str, str]:
    """sha256 of every file under root by relative path (leaving out logs that hold times and paths)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file() and not any(s in p.parts or p.name == s for s in skip)}


def _episode_ids(raw: Path) -> list[str]:
    return sorted(p.name for p in raw.iterdir() if (p / "manifest.json").exists())


STOCK_RAY = Path(__file__).resolve().parents[1] / "interop" / "ray_data_stock.py"
STORE_SKIP = ("ingest_log", "store.json", "episodes.parquet", "reports")  # times, store paths


def _square(x: int) -> int:
    return x * x


@task_resources(num_cpus=1, memory_mb=64)
def _reserved(_: int) -> tuple[dict, float | None]:
    import ray

    return ray.get_runtime_context().get_assigned_resources(), task_cpus()


def _fail_on_three(x: int) -> int:
    if x == 3:
        raise ValueError("three is refused")
    return x


def test_ordered_map_bounds_its_look_ahead_and_keeps_order(ray_executor):
    taken = []
    items = (taken.append(i) or i for i in range(12))
    out = []
    for value in ray_executor.map_ordered(_square, items, lookahead=3):
        out.append(value)
        assert len(taken) <= len(out) + 3  # never more than 3 handed out past what was yielded
    assert out == [i * i for i in range(12)]
    assert sorted(ray_executor.map_unordered(_square, range(7))) == [i * i for i in range(7)]


def test_a_task_reserves_what_its_stage_declares_and_is_told_its_cpus(ray_executor):
    [(assigned, told)] = list(ray_executor.map_unordered(_reserved, [0]))
    assert assigned.get("CPU") == 1 and assigned.get("memory") == 64 * 2**20 and told == 1
    from ltdata.sim.evaluate import run_episode
    from ltdata.stages.ingest import sync_episode
    from ltdata.stages.publish_worker import publish_source

    assert publish_source.ltdata_resources == TaskResources(1, 2048)  # encode: more than ingest's table work
    assert sync_episode.ltdata_resources == run_episode.ltdata_resources == TaskResources(1, 1024)


def test_a_task_that_raises_is_not_retried_and_raises_its_own_error(ray_executor):
    with pytest.raises(ValueError, match="three is refused"):
        list(ray_executor.map_unordered(_fail_on_three, range(5)))


def test_paths_a_worker_cannot_see_are_refused_before_any_work(ray_executor, tmp_path):
    ray_executor.check_paths([tmp_path], [tmp_path / "new" / "store"])
    with pytest.raises(InputError, match="cannot reach .*missing_raw.*storage every worker sees"):
        ray_executor.check_paths([tmp_path / "missing_raw"])


def test_ingest_on_ray_is_byte_identical_and_survives_a_killed_worker(ray_executor, raw_corpus, tmp_path):
    raw, _ = raw_corpus
    pipe = small_pipeline()
    local = ingest(raw, tmp_path / "local", pipe, executor=LocalExecutor(1))
    on_ray = ingest(raw, tmp_path / "ray", pipe, executor=ray_executor)
    assert on_ray.summary()["steps"] == local.summary()["steps"] > 0
    assert _digest(tmp_path / "ray", STORE_SKIP) == _digest(tmp_path / "local", STORE_SKIP)

    marker = tmp_path / "killed.pid"
    victim = _episode_ids(raw)[1]
    killer = RayExecutor(kill_once=KillOnce(str(marker), victim))
    again = ingest(raw, tmp_path / "killed", pipe, executor=killer)
    assert marker.exists(), "the chosen task's first attempt did not run (or did not kill its worker)"
    assert again.rejected_episodes == 0
    assert _digest(tmp_path / "killed", STORE_SKIP) == _digest(tmp_path / "local", STORE_SKIP)


def test_a_reject_raised_in_a_ray_worker_lands_in_the_report(ray_executor, raw_corpus, tmp_path):
    raw, _ = raw_corpus
    mixed = tmp_path / "raw"
    for eid in _episode_ids(raw):
        (mixed / eid).mkdir(parents=True)
        for f in (raw / eid).iterdir():
            (mixed / eid / f.name).symlink_to(f)
    bad = _episode_ids(raw)[0]
    manifest = json.loads((raw / bad / "manifest.json").read_text())
    (mixed / bad / "manifest.json").unlink()
    video = manifest["cameras"][0]["path"]
    (mixed / bad / video).unlink()
    (mixed / bad / video).write_bytes((raw / bad / video).read_bytes()[:5000])  # cut: a corrupt container
    (mixed / bad / "manifest.json").write_text(json.dumps(manifest))
    report = ingest(mixed, tmp_path / "store", small_pipeline(**{"inputs.allow_outside_paths": True}),
                    executor=ray_executor)
    assert report.rejected_episodes == 1
    rows = [r for r in report.rejects if r.record == bad or bad in r.file]
    assert rows and rows[0].reason in ("corrupt_container", "unreadable", "no_frames")
    assert rows[0].stage == "ingest" and video in rows[0].file


@pytest.fixture(scope="module")
def collect_store(raw_corpus, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ray_store") / "store"
    ingest(raw_corpus[0], root, small_pipeline())
    return root


@pytest.mark.parametrize("fmt", ["lerobot", "rlds"])
def test_publish_on_ray_is_byte_identical(ray_executor, collect_store, tmp_path, fmt):
    pipe = small_pipeline(**{"publish.layout": "collect", "publish.validation_share": 0.0})
    local = publish(collect_store, tmp_path / "local", pipe, fmt=fmt, executor=LocalExecutor(1))
    on_ray = publish(collect_store, tmp_path / "ray", pipe, fmt=fmt, executor=ray_executor)
    assert on_ray.episodes == local.episodes > 0
    assert _digest(tmp_path / "ray") == _digest(tmp_path / "local")


def test_collect_on_ray_is_byte_identical(ray_executor, tmp_path):
    cfg = CollectConfig(minutes=0.1, episode_minutes=0.05, seed=4, labels_per_episode=4)
    collect(tmp_path / "local", cfg, executor=LocalExecutor(1))
    collect(tmp_path / "ray", cfg, executor=ray_executor)
    local, on_ray = _digest(tmp_path / "local", ("reports",)), _digest(tmp_path / "ray", ("reports",))
    assert on_ray == local and len(local) >= 5
    assert not list(itertools.islice((p for p in (tmp_path / "ray").rglob(".*")), 1))  # no work files left


def test_eval_on_ray_through_the_cli_reports_what_one_local_worker_does(ray_executor, tmp_path):
    """`ltdata eval --executor ray` joins the session's Ray instance; every episode's numbers are the same."""
    argv = ["eval", "--policy", "random", "--families", "block2block,point2block", "--episodes", "1",
            "--max-steps", "4"]
    runs = {kind: CliRunner().invoke(app, [*argv, "--executor", kind, "--out", str(tmp_path / f"{kind}.json")])
            for kind in ("local", "ray")}
    assert all(r.exit_code == 0 for r in runs.values()), {k: r.output for k, r in runs.items()}
    local, on_ray = (json.loads((tmp_path / f"{kind}.json").read_text()) for kind in ("local", "ray"))
    assert on_ray == local and len(local["episodes"]) == 2
    assert all(e["path_length"] > 0 and e["steps"] == 4 for e in local["episodes"])


def test_to_ray_dataset_reads_steps_and_frames(ray_executor, collect_store, tmp_path):
    import ltdata
    from ltdata.load import load

    publish(collect_store, tmp_path / "ds", small_pipeline(**{"publish.layout": "collect"}))
    ep = load(tmp_path / "ds")[1]
    rows = ltdata.to_ray_dataset(tmp_path / "ds", episodes=[1]).take_all()
    assert len(rows) == ep.length and [r["frame_index"] for r in rows] == list(range(ep.length))
    assert (rows[3]["image"] == ep.frames().take([3])[0]).all()
    assert (rows[3]["action"] == ep.columns["action"][3]).all()
    assert ltdata.to_ray_dataset(collect_store, images=False).count() == load(collect_store).n_steps


def test_ray_datas_own_lerobot_reader_reads_what_ltdata_publishes(collect_store, tmp_path):
    """Ray Data's `read_lerobot` needs LeRobot >= 0.5 (Python 3.12): it runs in the newest-LeRobot venv."""
    from tests.formats.lerobot.test_lerobot_newest import _stock_python

    out = tmp_path / "ds"
    publish(collect_store, out, small_pipeline(**{"publish.layout": "collect"}))
    data = lerobot_fmt.read_data(out).sort_by("index")
    expected = tmp_path / "expected.npz"
    np.savez(expected, action=np.stack(data.column("action").to_numpy(zero_copy_only=False)),
             state=np.stack(data.column("observation.state").to_numpy(zero_copy_only=False)),
             camera_key=np.array("observation.images.main"))
    proc = subprocess.run([str(_stock_python()), str(STOCK_RAY), str(out), str(expected)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    info = lerobot_fmt.read_info(out)
    assert got["rows"] == info["total_frames"] and got["values_equal"]
    assert got["episodes"] == list(range(info["total_episodes"])) and got["frame_shapes"] == [[180, 320, 3]]  # HWC
