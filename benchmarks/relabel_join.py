"""relabel-join at the paper's scale: 300k labels over 16k ten-minute episodes.

The store is written directly in the store layout (not timed): episodes.parquet, runs.parquet
(some episodes split by a gap) and the primary-camera timeline index that relabel-join keeps in
the store, built by the same ``pieces()`` function from realistic 18k-frame tables (30 Hz video,
~1 % dropped frames). Timed, in a child process with one worker and Arrow single-threaded: the
whole ``ltdata relabel-join`` command (read 8 CSV batches, map, clean, merge, write), then a new
batch (incremental) and an unchanged re-run (the fixed cost: imports, opening the store). Wall and
CPU seconds are both shown: the machine may be shared, and CPU time is less sensitive to that.
Beside it: the one-off cost of building the timeline index, from real frame tables and from the
per-episode timeline files ingest writes (ms per episode), and a per-row Python mapping of the
same labels, for the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pcsv
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table  # noqa: E402

from ltdata.config import Pipeline  # noqa: E402
from ltdata.labels.synthetic import BLOCKS, VERBS  # noqa: E402
from ltdata.labels.timeline import INDEX_FILE, PIECE_SCHEMA, load_index, pieces, write_episode_timeline, write_index  # noqa: E402
from ltdata.stages.ingest import EPISODE_TABLE_SCHEMA, RUN_TABLE_SCHEMA  # noqa: E402
from ltdata.store import FRAME_SCHEMA, EpisodeFiles, Store, StoreInfo, atomic_write_json, atomic_write_parquet  # noqa: E402

PERIOD = 200_000_000  # 5 Hz
FPS = 30.0
TARGET = 100_000.0


def _episode_frames(rng: np.random.Generator, start_ns: int, n_frames: int,
                    drop: float) -> tuple[np.ndarray, np.ndarray]:
    slots = np.flatnonzero(rng.random(int(n_frames * (1 + 3 * drop)) + 10) >= drop)[:n_frames]
    capture = start_ns + np.rint(slots * (1e9 / FPS) * (1 + rng.normal(0, 2e-5))).astype(np.int64)
    video = np.rint(np.arange(n_frames) * 1e9 / FPS).astype(np.int64)
    return capture, video


def build_store(root: Path, n_eps: int, minutes: float, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    Store.create(root, StoreInfo(control_rate_hz=5.0, pipeline=Pipeline().to_dict()))
    n_frames = int(minutes * 60 * FPS)
    eps, runs, parts = [], [], []
    for i in range(n_eps):
        eid = f"ep{i:05d}"
        t0 = 1_700_000_000_000_000_000 + i * 10**12
        capture, video = _episode_frames(rng, t0 + 300_000_000, n_frames, 0.01)
        p = pieces(capture, video)
        parts.append((eid, p))
        first = -(-int(capture[0]) // PERIOD) * PERIOD
        n_total = int((capture[-1] - first) // PERIOD) - 1
        if rng.random() < 0.2:  # a gap of 3 ticks somewhere
            cut = int(rng.integers(n_total // 4, 3 * n_total // 4))
            spans = [(0, cut), (cut + 3, n_total - cut - 3)]
        else:
            spans = [(0, n_total)]
        for r, (k0, n) in enumerate(spans):
            runs.append({"episode_id": eid, "run": r, "n_steps": n, "first_tick": k0, "start_ns": first + k0 * PERIOD,
                         "end_ns": first + (k0 + n - 1) * PERIOD})
        eps.append({"episode_id": eid, "robot_id": "arm", "operator": "op", "raw_dir": "", "primary_camera": "main",
                    "cameras": ["main"], "n_steps": sum(n for _, n in spans), "n_runs": len(spans), "start_ns": first,
                    "end_ns": first + n_total * PERIOD, "duration_s": minutes * 60, "latency_s": 0.08,
                    "latency_method": "configured", "fingerprint": f"fp{i}", "metadata": "{}"})
    atomic_write_parquet(root / "episodes.parquet", pa.Table.from_pylist(eps, schema=EPISODE_TABLE_SCHEMA))
    atomic_write_parquet(root / "runs.parquet", pa.Table.from_pylist(runs, schema=RUN_TABLE_SCHEMA))
    cols = {k: np.concatenate([p[k] for _, p in parts]) for k in parts[0][1]}
    ids = np.concatenate([np.full(p["first_frame"].size, i) for i, (_, p) in enumerate(parts)])
    index = pa.table({"episode_id": pa.array([e for e, _ in parts]).take(pa.array(ids)),
                      "fingerprint": pa.array([f"fp{i}" for i in range(n_eps)]).take(pa.array(ids)),
                      **{k: pa.array(v) for k, v in cols.items()}}, schema=PIECE_SCHEMA)
    write_index(root / INDEX_FILE, index)
    atomic_write_json((root / INDEX_FILE).with_suffix(".json"), {
        "episodes": [e for e, _ in parts], "fingerprints": [f"fp{i}" for i in range(n_eps)],
        "pieces": [int(p["first_frame"].size) for _, p in parts]})
    return root


def write_label_batches(out: Path, n_labels: int, n_eps: int, minutes: float, files: int, seed: int = 1) -> list[Path]:
    rng = np.random.default_rng(seed)
    eid = np.char.add("ep", np.char.zfill(rng.integers(0, n_eps, n_labels).astype(str), 5))
    dur = rng.gamma(4.0, 5.8 / 4.0, n_labels).clip(0.3, 60)
    start = rng.uniform(0, minutes * 60 - dur)
    # ~87k distinct instructions out of 300k (the paper's ratio): templates x objects x noise
    verbs, blocks = np.array(VERBS), np.array(BLOCKS)
    words = np.array(["up", "down", "left", "right", "to the top left corner", "to the center", "next to the",
                      "away from the", "a bit", "slightly"])
    verb = np.char.add(verbs[rng.integers(0, 4, n_labels)], " ")
    verb_block = np.char.add(verb, blocks[rng.integers(0, 8, n_labels)])
    text = np.char.add(verb_block, np.char.add(" ", words[rng.integers(0, 10, n_labels)]))
    tail = rng.integers(0, int(n_labels * 0.25), n_labels).astype(str)  # -> ~87k distinct of 300k, as in the paper
    text = np.where(rng.random(n_labels) < 0.3, np.char.add(np.char.add(text, " #"), tail), text)
    noisy = rng.random(n_labels)
    text = np.where(noisy < 0.1, np.char.add(text, "!"), text)
    text = np.where((noisy > 0.1) & (noisy < 0.15), np.char.add("  “", np.char.add(text, "”  ")), text)
    table = pa.table({"episode_id": eid, "start_s": np.round(start, 3), "end_s": np.round(start + dur, 3),
                      "instruction": text, "annotator": np.char.add("ann", rng.integers(0, 40, n_labels).astype(str))})
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, chunk in enumerate(np.array_split(np.arange(n_labels), files)):
        p = out / f"batch{k:02d}.csv"
        pcsv.write_csv(table.take(pa.array(chunk)), p)
        paths.append(p)
    return paths


CHILD = r"""
import json, resource, sys, time
import pyarrow as pa
pa.set_cpu_count(1); pa.set_io_thread_count(1)
from ltdata_cli.main import app
args = json.loads(sys.argv[1])
r0, t = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
try:
    app(args, standalone_mode=False)
except SystemExit as exc:
    if exc.code:
        raise
wall, r1 = time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF)
cpu = r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime
print("RESULT", json.dumps({"wall_s": wall, "cpu_s": cpu, "peak_mb": r1.ru_maxrss / 1024}))
"""


def run_child(args: list[str]) -> dict:
    env = {"OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, "-c", CHILD, json.dumps(args)], capture_output=True, text=True,
                         env={**os.environ, **env})
    if res.returncode:
        raise SystemExit(res.stderr[-3000:])
    return json.loads(res.stdout.split("RESULT", 1)[1])


def index_build_ms(root: Path, n: int, minutes: float) -> tuple[float, float]:
    """Cold timeline-index build (ms per episode): from realistic frame tables, and from the
    per-episode timeline files ingest writes (what a store ingested by this version has)."""
    rng = np.random.default_rng(5)
    n_frames = int(minutes * 60 * FPS)
    eps = []
    for i in range(n):
        eid = f"cold{i:04d}"
        capture, video = _episode_frames(rng, 10**18 + i * 10**12, n_frames, 0.01)
        receive = pa.array(capture + 80_000_000)
        f = pa.Table.from_arrays([pa.array(np.arange(n_frames)), pa.array(video // 33_333), pa.array(video / 1e9),
                                  pa.array(np.arange(n_frames)), receive, receive, pa.array(capture),
                                  pa.nulls(n_frames, pa.int64())], schema=FRAME_SCHEMA)
        (root / "episodes" / eid).mkdir(parents=True, exist_ok=True)
        pq.write_table(f, root / "episodes" / eid / "frames.main.parquet")
        eps.append({"episode_id": eid, "primary_camera": "main", "fingerprint": "x"})
    Store.create(root, StoreInfo(control_rate_hz=5.0, pipeline={}))
    t = time.perf_counter()
    load_index(Store(root), pa.Table.from_pylist(eps))
    from_frames = (time.perf_counter() - t) / n * 1e3
    for e in eps:
        d = root / "episodes" / e["episode_id"]
        write_episode_timeline(EpisodeFiles(d), e["episode_id"], pq.read_table(d / "frames.main.parquet"),
                               e["fingerprint"])
    shutil.rmtree(root / Path(INDEX_FILE).parent)
    t = time.perf_counter()
    load_index(Store(root), pa.Table.from_pylist(eps))
    return from_frames, (time.perf_counter() - t) / n * 1e3


def naive_rate(store_root: Path, label_file: Path, limit: int) -> float:
    """Per-row Python mapping of the same labels (same index, same rules) for the ratio."""
    store = Store.open(store_root)
    idx = pq.read_table(store_root / INDEX_FILE).to_pylist()
    by_ep: dict[str, list] = {}
    for p in idx:
        by_ep.setdefault(p["episode_id"], []).append(p)
    runs: dict[str, list] = {}
    for r in store.runs().to_pylist():
        runs.setdefault(r["episode_id"], []).append(r)
    rows = pcsv.read_csv(label_file).slice(0, limit).to_pylist()
    import re

    t = time.perf_counter()
    out = []
    for row in rows:
        ps = by_ep[row["episode_id"]]
        caps = []
        for tsec in (row["start_s"], row["end_s"]):
            tn = tsec * 1e9
            p = max((q for q in ps if q["video0_ns"] <= tn), key=lambda q: q["video0_ns"])
            k = min(int((tn - p["video0_ns"]) // p["video_step_ns"]) if p["video_step_ns"] else 0, p["n_frames"] - 1)
            caps.append(p["capture0_ns"] + round(k * p["capture_step_ns"]))
        text = re.sub(r"\s+", " ", re.sub(r"[^\w\s]", " ", row["instruction"].replace("'", ""))).strip()
        for r in runs[row["episode_id"]]:
            k0 = max(0, -((r["start_ns"] - caps[0]) // PERIOD))
            k1 = min(r["n_steps"] - 1, (caps[1] - r["start_ns"]) // PERIOD - 1)
            if k1 >= k0:
                out.append((row["episode_id"], r["run"], k0, k1, text))
    return len(rows) / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="1.6k episodes / 30k labels (under a minute)")
    ap.add_argument("--workdir", type=Path, default=None)
    a = ap.parse_args()
    n_eps, n_labels = (1_600, 30_000) if a.quick else (16_000, 300_000)
    minutes = 10.0
    work = Path(a.workdir or tempfile.mkdtemp(prefix="bench_relabel_"))
    t = time.perf_counter()
    store = build_store(work / "store", n_eps, minutes)
    batches = write_label_batches(work / "labels", n_labels, n_eps, minutes, files=8)
    extra = write_label_batches(work / "labels_new", n_labels // 30, n_eps, minutes, files=1, seed=9)
    gen_s = time.perf_counter() - t
    runs = [run_child(["relabel-join", str(store), *map(str, batches), "--replace", "--json"]) for _ in range(3)]
    full = sorted(runs, key=lambda r: r["wall_s"])[1]  # median of 3: the machine may be shared
    incr = run_child(["relabel-join", str(store), *map(str, batches + extra), "--json"])
    again = run_child(["relabel-join", str(store), *map(str, batches + extra), "--json"])
    meta = json.loads((store / "segments.json").read_text())
    segs = pq.read_metadata(store / "segments.parquet").num_rows
    cold_ms, ingested_ms = index_build_ms(work / "cold", 40 if a.quick else 100, minutes)
    naive = naive_rate(store, batches[0], 3_000 if a.quick else 10_000)
    rate = n_labels / full["wall_s"]

    def row(name: str, n: int, r: dict) -> tuple[str, ...]:
        return (name, f"{n:,}", f"{r['wall_s']:.2f}", f"{r['cpu_s']:.2f}", f"{n / r['wall_s']:,.0f}" if n else "-",
                f"{r['peak_mb']:.0f}")

    rows = [row("relabel-join, all batches (median of 3)", n_labels, full),
            row("+ new batch (incremental)", n_labels // 30, incr), row("unchanged re-run (fixed cost)", 0, again),
            ("per-row Python mapping (ratio)", "subset", "-", "-", f"{naive:,.0f}", "-")]
    print_table(f"relabel-join: {n_eps:,} episodes x {minutes:g} min, {n_labels:,} labels in 8 CSV files "
                f"(store generated in {gen_s:.0f} s, not timed; {segs:,} segments)",
                rows, ("run", "labels", "wall s", "cpu s", "labels/s", "peak MB"))
    print(f"  vectorized / per-row Python: {rate / naive:.1f}x; labels per CPU second: {n_labels / full['cpu_s']:,.0f}")
    print(f"  one-off timeline index per episode: {cold_ms:.1f} ms from frame tables "
          f"({cold_ms * n_eps / 1e3:.0f} s for {n_eps:,}), "
          f"{ingested_ms:.1f} ms from the timeline files ingest writes ({ingested_ms * n_eps / 1e3:.0f} s)")
    walls = ", ".join(f"{r['wall_s']:.2f}" for r in runs)
    print(f"  files recorded: {len(meta['files'])}; all-batch runs: {walls} s; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(json.dumps({"bench": "relabel_join", "labels_per_s": round(rate),
                      "labels_per_cpu_s": round(n_labels / full["cpu_s"]),
                      "peak_mb": round(full["peak_mb"]), "incremental_s": round(incr["wall_s"], 2),
                      "index_ms_per_episode": round(cold_ms, 2), "index_ms_per_ingested_episode": round(ingested_ms, 2),
                      "vs_per_row": round(rate / naive, 1), "target": TARGET, "met": bool(rate >= TARGET)}))


if __name__ == "__main__":
    main()
