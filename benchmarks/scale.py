"""Ray executor overhead and scaling, and the per-core rates the sizing table in docs/scale.md uses.

One corpus, side by side in one run, after one untimed in-process pass that pays the imports (Ray is
started and its workers warm before it is timed; the local executor starts its worker processes for
every pass of a stage, as it does in a real run):
  ingest --camera-latency auto   (decode-heavy: every frame of every video is decoded once)
  publish --format lerobot        (encode-heavy: every published frame is encoded once)
through the local executor with 1 and 2 workers and Ray with 2 and 1 CPUs, each Ray instance on a
node of that many cores (the benchmark's processes confined to them with `sched_setaffinity`: a
1-CPU task's codec helper threads would otherwise borrow the idle second core, ~1.6 cores busy,
and hide the scaling). Targets: Ray with 2 CPUs within 1.25x of local with 2 workers (the
overhead budget on this 2-core machine) and Ray 2 CPUs >= 1.7x faster than Ray 1 CPU (scaling).
From the one-worker run: video seconds per CPU second of each stage; from the 2-worker run: the
parent's own CPU seconds per video second (its serial share) and the workers' peak resident set
(what a task's memory reservation covers); these give the core-hours and wall-time rows for the
paper's 2.7k collect hours.

    python benchmarks/scale.py [--quick] [--workdir bench_out/scale]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "benchmarks"), str(ROOT)]
from _common import print_table  # noqa: E402

from ltdata.config import apply_overrides, load_pipeline  # noqa: E402
from ltdata.executor import LocalExecutor  # noqa: E402
from ltdata.sim.evaluate import EvalConfig, evaluate  # noqa: E402
from ltdata.sources.synthetic import generate_corpus  # noqa: E402
from ltdata.stages.ingest import ingest  # noqa: E402
from ltdata.stages.publish import publish  # noqa: E402

PAPER_COLLECT_HOURS = 2700  # Interactive Language: 2.7k collect hours (paper, section 4 / appendix)
CORES = (64, 512)
TARGETS = {"ray2_vs_local2": 1.25, "ray_scaling_2_vs_1": 1.7}
STAGES = ("ingest", "publish", "eval")


def _square(x: int) -> int:
    return x * x


def _warm(executor) -> None:
    """Start the executor's workers (and their imports) before anything is timed."""
    list(executor.map_unordered(_square, range(4)))


def _children_peak_mb() -> float:
    """The largest peak resident set (VmHWM) among this process's live child processes, MB (Linux /proc)."""
    me, peak = os.getpid(), 0.0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rpartition(")")[2].split()[1]) != me:
                continue
            hwm = [ln for ln in (stat.parent / "status").read_text().splitlines() if ln.startswith("VmHWM:")]
        except (OSError, ValueError, IndexError):
            continue
        if hwm:
            peak = max(peak, int(hwm[0].split()[1]) / 1024)
    return peak


def _run(fn: Callable[[], object]) -> tuple[float, float, float]:
    """Wall seconds and the parent's own CPU seconds of one call, and the largest peak resident set (MB)
    of a local worker process during it (sampled: what a task's memory reservation has to cover)."""
    peak, watch_cpu, done = [0.0], [0.0], threading.Event()

    def watch() -> None:
        while not done.wait(0.2):
            peak[0] = max(peak[0], _children_peak_mb())
        watch_cpu[0] = time.thread_time()  # left out of the parent's CPU seconds

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    w, c = time.perf_counter(), time.process_time()
    try:
        fn()
    finally:
        done.set()
        watcher.join()
    return time.perf_counter() - w, time.process_time() - c - watch_cpu[0], peak[0]


def eval_config(episodes: int) -> EvalConfig:
    """The eval stage: oracle episodes of one family, no video (single-threaded PyBullet, unlike the codecs)."""
    return EvalConfig(policy="oracle", families=("block2block",), episodes=episodes, max_steps=40, seed=0)


def stage_runs(raw: Path, work: Path, executor, tag: str, eval_episodes: int) -> dict[str, tuple[float, float, float]]:
    pipe = apply_overrides(load_pipeline("language_table_real"), {"camera.latency": "auto"})
    pub = apply_overrides(pipe, {"publish.layout": "collect", "publish.validation_share": 0.0})
    store, out = work / f"store_{tag}", work / f"lerobot_{tag}"
    shutil.rmtree(store, ignore_errors=True), shutil.rmtree(out, ignore_errors=True)
    return {"ingest": _run(lambda: ingest(raw, store, pipe, executor=executor, qa_plots=False)),
            "publish": _run(lambda: publish(store, out, pub, executor=executor)),
            "eval": _run(lambda: evaluate(eval_config(eval_episodes), executor=executor))}


def ray_runs(raw: Path, work: Path, cpus: int, eval_episodes: int) -> dict[str, tuple[float, float, float]]:
    import ray

    from ltdata.executor.ray import RayExecutor

    every_core = os.sched_getaffinity(0)
    os.sched_setaffinity(0, sorted(every_core)[:cpus])  # a node of `cpus` cores: Ray's processes inherit it
    ex = RayExecutor("local", num_cpus=cpus)
    try:
        _warm(ex)
        evaluate(eval_config(2 * cpus), executor=ex)  # every worker imports PyBullet and builds its world once
        return stage_runs(raw, work, ex, f"ray{cpus}", eval_episodes)
    finally:
        ray.shutdown()
        os.sched_setaffinity(0, every_core)


def sizing(video_s: float, one: dict[str, tuple[float, ...]], two: dict[str, tuple[float, ...]]) -> list[tuple]:
    """Core-hours per stage for the paper's corpus and wall hours on CORES, bounded below by the parent's
    serial share (its CPU seconds per video second in the 2-worker run). The per-core rate is video
    seconds per CPU second of the in-process 1-worker run (every thread: FFmpeg decodes with several),
    which contention on a shared machine inflates far less than wall time."""
    rows = []
    total_s = PAPER_COLLECT_HOURS * 3600
    for stage in ("ingest", "publish"):
        per_core = video_s / one[stage][1]  # video seconds per core (CPU) second
        core_h = total_s / per_core / 3600
        parent_h = total_s * two[stage][1] / video_s / 3600
        walls = [max(core_h / n, parent_h) for n in CORES]
        bound = core_h / parent_h if parent_h > 0 else float("inf")  # beyond this many cores the parent is the limit
        rows.append((stage, f"{per_core:.1f}", f"{core_h:,.0f}", f"{parent_h:,.1f}", *(f"{w:,.1f}" for w in walls),
                     f"{bound:,.0f}"))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="4 episodes of 10 s instead of 8 of 30 s (and 4 eval "
                    "episodes instead of 8)")
    ap.add_argument("--workdir", type=Path, default=Path("bench_out/scale"))
    args = ap.parse_args()
    n, dur = (4, 10.0) if args.quick else (8, 30.0)
    raw = args.workdir / f"raw_{n}x{dur:g}s"
    if not (raw / ".complete").exists():
        shutil.rmtree(raw, ignore_errors=True)
        generate_corpus(raw, n, seed=3, latency_range=(0.05, 0.15), duration_s=dur, width=640, height=360,
                        bit_rate=1_000_000)
        (raw / ".complete").touch()

    stage_runs(raw, args.workdir, LocalExecutor(1), "warmup", 1)  # imports and first-call costs, not timed
    runs: dict[str, dict[str, tuple[float, float, float]]] = {}
    for workers in (1, 2):
        ex = LocalExecutor(workers)
        _warm(ex)
        runs[f"local{workers}"] = stage_runs(raw, args.workdir, ex, f"local{workers}", n)
    for cpus in (2, 1):
        runs[f"ray{cpus}"] = ray_runs(raw, args.workdir, cpus, n)
    report(args.quick, n, dur, runs)


def report(quick: bool, n: int, dur: float, runs: dict[str, dict[str, tuple[float, float, float]]]) -> None:
    """The tables and the JSON line."""
    video_s = n * dur
    print_table(f"wall seconds, {n} episodes x {dur:g} s of 640x360 video, {n} oracle eval episodes "
                "(parent CPU s in brackets)",
                [(name, *(f"{r[s][0]:.2f} ({r[s][1]:.2f})" for s in STAGES)) for name, r in runs.items()],
                ("executor", "ingest auto", "publish lerobot", "eval oracle"))
    wall = {name: sum(r[s][0] for s in STAGES) for name, r in runs.items()}
    figures = {"ray2_vs_local2": wall["ray2"] / wall["local2"], "ray_scaling_2_vs_1": wall["ray1"] / wall["ray2"],
               "local_scaling_2_vs_1": wall["local1"] / wall["local2"],
               "ray_eval_scaling_2_vs_1": runs["ray1"]["eval"][0] / runs["ray2"]["eval"][0],
               "cpu_per_wall_1_worker": sum(runs["local1"][s][1] for s in STAGES) / wall["local1"]}
    print_table("ratios (all stages together, unless named)",
                [(k, f"{v:.3f}", TARGETS.get(k, "-")) for k, v in figures.items()], ("figure", "value", "target"))
    print_table(f"sizing for {PAPER_COLLECT_HOURS:,} collect hours (1-worker CPU rates; wall >= parent's share)",
                sizing(video_s, runs["local1"], runs["local2"]),
                ("stage", "video s / core s", "core-hours", "parent hours", *(f"wall h, {c} cores" for c in CORES),
                 "parent-bound beyond (cores)"))
    met = figures["ray2_vs_local2"] <= TARGETS["ray2_vs_local2"] and \
        figures["ray_scaling_2_vs_1"] >= TARGETS["ray_scaling_2_vs_1"]
    rates = {s: {"video_s_per_core_s": round(video_s / runs["local1"][s][1], 2),
                 "parent_cpu_s_per_video_s": round(runs["local2"][s][1] / video_s, 4),
                 "worker_peak_rss_mb": round(runs["local2"][s][2])} for s in ("ingest", "publish")}
    rates["eval"] = {"episodes_per_core_s": round(n / runs["local1"]["eval"][1], 3),
                     "worker_peak_rss_mb": round(runs["local2"]["eval"][2])}
    print(json.dumps({"bench": "scale", "quick": quick, **{k: round(v, 3) for k, v in figures.items()},
                      "wall_s": {k: round(v, 2) for k, v in wall.items()}, "rates": rates, "target": TARGETS,
                      "met": met}))


if __name__ == "__main__":
    main()
