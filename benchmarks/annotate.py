"""`ltdata annotate`: seeking a 10-minute 640x360 episode and opening a 1,000-episode store's list.

Seek: a synthetic 10-minute 640x360 30 fps episode (libx264 as a recorder writes it: a keyframe every
250 frames) is ingested; the annotate app is served on 127.0.0.1 (the real server, guard included)
and 200 random frames are fetched one after another over one keep-alive connection, as the page
does, each timed from request to the last JPEG byte. Side by side: frames served from the source
video (no proxy), then from the keyframe-dense proxy the app makes once per episode (its build time
shown), then 300 frames of playback (consecutive frames).

List: a 1,000-episode store (episodes table written directly, one label log per episode with 24
labels of two annotators, i.e. the paper's quota done); timed: the annotate session's start (the
first one compacts every label file), then ``GET /api/episodes`` (progress per annotator and
horizon for every episode).
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table  # noqa: E402

from ltdata.annotate.app import Session, annotate_session, build_app  # noqa: E402
from ltdata.annotate.catalog import StoreCatalog  # noqa: E402
from ltdata.annotate.labellog import LOG_SUFFIX  # noqa: E402
from ltdata.annotate.video import PROXY_GOP  # noqa: E402
from ltdata.config import Pipeline, apply_overrides  # noqa: E402
from ltdata.sources.synthetic import SyntheticSpec, write_synthetic_episode  # noqa: E402
from ltdata.stages.ingest import EPISODE_TABLE_SCHEMA, ingest  # noqa: E402
from ltdata.store import ANNOTATIONS_DIR, Store, StoreInfo, atomic_write_parquet  # noqa: E402
from ltdata.web.server import LocalServer  # noqa: E402

SEEK_TARGET_MS = 100.0
LIST_TARGET_S = 1.0


class Client:
    """One keep-alive HTTP connection with the session token, like the page's."""

    def __init__(self, server: LocalServer):
        self.conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=60)
        self.headers = {"X-Ltdata-Token": server.guard.token}
        self.cpu_ms: list[float] = []

    def get(self, path: str) -> tuple[float, bytes]:
        t, cpu = time.perf_counter(), time.process_time()
        self.conn.request("GET", path, headers=self.headers)
        r = self.conn.getresponse()
        body = r.read()
        if r.status != 200:
            raise RuntimeError(f"GET {path}: {r.status} {body[:200]!r}")
        self.cpu_ms.append((time.process_time() - cpu) * 1000)  # server and client share this process
        return (time.perf_counter() - t) * 1000, body


def _serve(session: Session) -> LocalServer:
    server = LocalServer(0)
    server.start(build_app(session))
    return server


def _seeks(session: Session, eid: str, frames: list[int]) -> tuple[list[float], list[float]]:
    """Wall and CPU milliseconds of each frame request."""
    server = _serve(session)
    try:
        client = Client(server)
        client.get(f"/api/episodes/{eid}")
        wall = [client.get(f"/api/episodes/{eid}/frames/{k}.jpg")[0] for k in frames]
        return wall, client.cpu_ms[1:]
    finally:
        server.close()


def seek_bench(work: Path, minutes: float, n_seeks: int) -> dict:
    pipeline = apply_overrides(Pipeline(), {"camera.width": 640, "camera.height": 360})
    t = time.perf_counter()
    spec = SyntheticSpec(episode_id="long", duration_s=minutes * 60, width=640, height=360)
    write_synthetic_episode(work / "raw", spec)
    ingest(work / "raw", work / "store", pipeline, qa_plots=False)
    made_s = time.perf_counter() - t
    store = Store.open(work / "store")
    catalog = StoreCatalog(store)  # serves the source: no proxy is built
    n = catalog.episode("long")["n_frames"]
    frames = random.Random(0).sample(range(n), n_seeks)
    source, source_cpu = _seeks(Session(catalog, "view"), "long", frames)
    gop = catalog._reader("long").gop
    catalog.close()
    t = time.perf_counter()
    cat = StoreCatalog(store)
    row = cat.check("long")
    cat.proxies.build("long", row["primary_camera"], row["fingerprint"], store.frame_source("long", "main"),
                      store.frames("long", "main").column("pts").to_numpy())
    build_s = time.perf_counter() - t
    proxy, proxy_cpu = _seeks(Session(cat, "view"), "long", frames)
    start = random.Random(1).randrange(n - 300)
    play, play_cpu = _seeks(Session(cat, "view"), "long", list(range(start, start + 300)))
    cat.close()
    return {"frames": n, "source_gop": gop, "made_s": made_s, "source": source, "proxy": proxy, "build_s": build_s,
            "play": play, "source_cpu": source_cpu, "proxy_cpu": proxy_cpu, "play_cpu": play_cpu}


def _fake_store(root: Path, n_eps: int) -> Path:
    """1,000 ten-minute episodes in the episodes table, each with the paper's 24 labels (2 annotators)."""
    Store.create(root, StoreInfo(control_rate_hz=5.0, pipeline=Pipeline().to_dict()))
    rows = []
    for i in range(n_eps):
        rows.append({"episode_id": f"ep{i:05d}", "robot_id": "arm", "operator": "op", "raw_dir": f"/raw/ep{i:05d}",
                     "primary_camera": "main", "cameras": ["main"], "n_steps": 3000, "n_runs": 1,
                     "start_ns": i * 10**12, "end_ns": i * 10**12 + 600 * 10**9, "duration_s": 600.0, "latency_s": 0.08,
                     "latency_method": "configured", "fingerprint": f"fp{i}",
                     "metadata": json.dumps({"prompts": ["make a line"]})})
    atomic_write_parquet(root / "episodes.parquet", pa.Table.from_pylist(rows, schema=EPISODE_TABLE_SCHEMA))
    logs = root / ANNOTATIONS_DIR
    logs.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n_eps):
        lines = []
        for j in range(24):  # the log format of ltdata/annotate/labellog.py: one "put" per label
            who = "alice" if j % 2 else "bob"
            start = int(rng.integers(0, 17000))
            length = int(rng.integers(30, 110)) if j < 12 else int(rng.integers(130, 700))
            lines.append(json.dumps({"op": "put", "label_id": f"{who}-{i}-{j}", "annotator": who, "start_frame": start,
                                     "end_frame": start + length, "instruction": f"push the block {j}",
                                     "duration_s": length / 30.0, "at": 0.0}))
        (logs / f"ep{i:05d}{LOG_SUFFIX}").write_text("\n".join(lines) + "\n")
    return root


def list_bench(work: Path, n_eps: int) -> dict:
    root = _fake_store(work / "many", n_eps)
    out = {}
    for key in ("first_start", "start"):
        t = time.perf_counter()
        session = annotate_session(root, "alice")
        out[key + "_s"] = time.perf_counter() - t
    server = _serve(session)
    try:
        client = Client(server)
        out["list_s"], body = client.get("/api/episodes")
        out["list_s"] /= 1000
        out["list_again_s"] = client.get("/api/episodes")[0] / 1000
    finally:
        server.close()
    episodes = json.loads(body)
    done = episodes[0]["progress"]
    assert len(episodes) == n_eps and done["alice"]["short"] + done["bob"]["short"] == 12
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a 1-minute episode and 200 episodes in the list (< 1 minute)")
    args = ap.parse_args()
    minutes, n_eps = (1.0, 200) if args.quick else (10.0, 1000)
    work = Path(tempfile.mkdtemp(prefix="ltdata-annotate-bench-"))
    try:
        s = seek_bench(work, minutes, 200)
        lst = list_bench(work, n_eps)
    finally:
        shutil.rmtree(work, ignore_errors=True)

    def pct(v, q):
        return round(float(np.percentile(v, q)), 1)

    def row(name, key):
        v, c = s[key], s[key + "_cpu"]
        return name, pct(v, 50), pct(v, 99), round(max(v), 1), pct(c, 50), pct(c, 99)

    print_table(f"seek: {minutes:g}-minute 640x360 episode, {s['frames']} frames, 200 random frames over HTTP (ms)", [
        row(f"source video (GOP {s['source_gop']})", "source"),
        row(f"keyframe-dense proxy (GOP {PROXY_GOP})", "proxy"),
        row("proxy, playback (300 consecutive)", "play"),
    ], ("served from", "wall p50", "wall p99", "wall max", "CPU p50", "CPU p99"))
    print(f"  machine load average while measuring: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores (wall times "
          "include waiting for a core; CPU times do not)")
    print(f"  p99 source / proxy: {pct(s['source'], 99) / max(pct(s['proxy'], 99), 1e-9):.1f}x; proxy built once in "
          f"{s['build_s']:.1f} s; playback {1000 / np.mean(s['play']):.0f} frames/s")
    print_table(f"list: {n_eps}-episode store, 24 labels per episode", [
        ("session start, first (compacts every label file)", f"{lst['first_start_s']:.2f}"),
        ("session start", f"{lst['start_s']:.2f}"),
        ("GET /api/episodes (first)", f"{lst['list_s']:.3f}"),
        ("GET /api/episodes (again)", f"{lst['list_again_s']:.3f}"),
    ], ("step", "seconds"))
    seek_p99 = pct(s["proxy"], 99)
    met = seek_p99 <= SEEK_TARGET_MS and lst["list_s"] <= LIST_TARGET_S
    print(json.dumps({"bench": "annotate", "quick": args.quick, "episode_minutes": minutes, "frames": s["frames"],
                      "source_gop": s["source_gop"], "source_seek_p50_ms": pct(s["source"], 50),
                      "source_seek_p99_ms": pct(s["source"], 99), "proxy_seek_p50_ms": pct(s["proxy"], 50),
                      "proxy_seek_p99_ms": seek_p99, "proxy_seek_cpu_p99_ms": pct(s["proxy_cpu"], 99),
                      "proxy_build_s": round(s["build_s"], 2), "load_average": round(os.getloadavg()[0], 1),
                      "playback_fps": round(1000 / float(np.mean(s["play"])), 1), "list_episodes": n_eps,
                      "list_s": round(lst["list_s"], 3), "session_start_s": round(lst["start_s"], 3),
                      "target": {"seek_p99_ms": SEEK_TARGET_MS, "list_s": LIST_TARGET_S}, "met": met}))


if __name__ == "__main__":
    main()
