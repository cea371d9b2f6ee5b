"""Ingest speed, camera-latency accuracy and confidence, frame clock and frame choice, on two generated corpora.

Rows, each side by side in one run, one worker, the same decoder threading on both sides:
  realstyle  episodes an independent recorder wrote (tests/support/realstyle.py: sensor noise on the
             measured effector, first-order arm lag, capture and receive jitter, drops, still spells,
             partial clock overlap, libx264 B-frames, moov first or last): 20 x 60 s with latency
             uniform in 0-300 ms, each its own camera, plus 10 x 30 s of one camera sharing 80 ms
  synthetic  ltdata's own synthetic generator (ltdata/sources/synthetic.py): 20 x 60 s, 0-300 ms

For each: plain ingest (configured latency, no pixels) vs PyAV merely demuxing the same videos (<= 2x),
ingest --camera-latency auto vs a bare PyAV decode loop (<= 1.5x), latency errors against the truth,
confidence and calibration (|error| <= 3 x stated standard error on every episode), the aggregate of a
camera whose episodes share one latency (within 5 ms), ticks whose frame matches the truth (100 %,
+-1 within 2 ms of a capture boundary), slot numbering of the frame clock (0 errors), and peak RSS of
a fresh process for 1x and 4x a slice of the corpus (<= 1.2x).

    python benchmarks/ingest.py [--quick] [--workdir bench_out/ingest]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "benchmarks"), str(ROOT)]
from _common import print_table, timed  # noqa: E402

from ltdata.config import Pipeline, apply_overrides, load_pipeline  # noqa: E402
from ltdata.sources.synthetic import generate_corpus  # noqa: E402
from ltdata.stages.ingest import LATENCY_DIR, aggregate_latency, ingest  # noqa: E402
from ltdata.store import Store  # noqa: E402
from tests.support.frame_truth import frame_ok, schedule, true_frames  # noqa: E402
from tests.support.realstyle import PIPELINE_OVERRIDES, write_corpus  # noqa: E402

SHARED_LATENCY_S = 0.08


@dataclass(frozen=True)
class Corpus:
    name: str
    raw: Path
    pipeline: Pipeline
    camera: str
    main: str  # episode-id prefix of the 0-300 ms episodes
    shared: str  # episode-id prefix of the one-latency camera ("" = none)


def _cached(raw: Path, make) -> Path:
    if not (raw / ".complete").exists():
        shutil.rmtree(raw, ignore_errors=True)
        print(f"generating {raw.name} (cached for later runs) ...", flush=True)
        make(raw)
        (raw / ".complete").touch()
    return raw


def realstyle(workdir: Path, quick: bool) -> Corpus:
    n, dur, n_sh, dur_sh = (2, 30.0, 2, 30.0) if quick else (20, 60.0, 10, 30.0)

    def make(raw: Path) -> None:
        write_corpus(raw, n, seed=2025, latency_range=(0.0, 0.3), prefix="rs", duration_s=dur)
        write_corpus(raw, n_sh, seed=2026, latency_range=(SHARED_LATENCY_S,) * 2, prefix="sh", robot_ids=["arm-shared"],
                     duration_s=dur_sh)

    raw = _cached(workdir / f"realstyle_{n}x{dur:g}s_{n_sh}x{dur_sh:g}s", make)
    pipeline = apply_overrides(load_pipeline("language_table_real"), PIPELINE_OVERRIDES)
    return Corpus("realstyle", raw, pipeline, "cam0", "rs", "sh")


def synthetic(workdir: Path, quick: bool) -> Corpus:
    n, dur = (3, 30.0) if quick else (20, 60.0)

    def make(raw: Path) -> None:
        generate_corpus(raw, n, seed=2024, latency_range=(0.0, 0.3), duration_s=dur, width=640, height=360,
                        bit_rate=1_000_000, jitter_s=0.005, drop_rate=0.02, still_share=0.25)

    raw = _cached(workdir / f"synthetic_{n}x{dur:g}s", make)
    return Corpus("synthetic", raw, load_pipeline("language_table_real"), "main", "ep", "")


def read_all(videos: list[Path], decode: bool) -> int:
    """PyAV alone over the videos: demux the packets, or decode every frame (threading AUTO)."""
    import av

    n = 0
    for v in videos:
        with av.open(str(v)) as c:
            s = c.streams.video[0]
            s.thread_type = "AUTO"
            n += sum(1 for _ in c.decode(s)) if decode else sum(1 for p in c.demux(s) if p.pts is not None)
    return n


def timings(c: Corpus, workdir: Path, rounds: int) -> tuple[dict[str, float], Store]:
    """Seconds of each side, interleaved rounds (demux, plain, decode, auto): the fastest round of
    each (the least disturbed on a shared machine) as wall time, and its CPU time (all threads)."""
    videos = sorted(c.raw.glob(f"*/{c.camera}.mp4"))
    auto = apply_overrides(c.pipeline, {"camera.latency": "auto"})
    out = workdir / f"stores_{c.raw.name}"
    read_all(videos[:1], decode=False), read_all(videos[:1], decode=True)  # page cache and imports warm for both
    ingest(c.raw, out / "warm", c.pipeline, qa_plots=False)
    runs = {
        "demux": lambda: read_all(videos, decode=False),
        "plain": lambda: ingest(c.raw, out / "plain", c.pipeline, qa_plots=False),
        "decode": lambda: read_all(videos, decode=True),
        "auto": lambda: ingest(c.raw, out / "auto", auto, qa_plots=False),
    }
    wall: dict[str, list[float]] = {k: [] for k in runs}
    cpu: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(rounds):
        for name, run in runs.items():
            shutil.rmtree(out / name, ignore_errors=True)  # a fresh store: nothing resumed, nothing cached
            t: dict[str, float] = {}
            c0 = time.process_time()
            with timed(t, name):
                run()
            wall[name].append(t[name])
            cpu[name].append(time.process_time() - c0)
    best = {name: int(np.argmin(v)) for name, v in wall.items()}
    result = {name: wall[name][i] for name, i in best.items()}
    result.update({f"cpu_{name}": cpu[name][i] for name, i in best.items()})
    return result, Store.open(out / "auto")


def _truth(raw: Path, eid: str) -> dict[str, np.ndarray]:
    return dict(np.load(raw / eid / "truth.npz"))


def frame_match(store: Store, c: Corpus, eids: list[str], judge: str = "truth") -> float:
    """Share of ticks whose frame is right (tests/support/frame_truth.py): the latest truly captured at or
    before the tick, one off only across a capture within 2 ms of it. `judge` "oracle": the frames a
    perfect frame clock with the true latency picks (the truth's jitter-free schedule) instead of the
    ingest's: the ceiling for any timing from receive times, as the ~1 ms capture jitter about the
    schedule is in no receive time; "schedule": the ingest's frames, one off also allowed within 2 ms
    of the scheduled capture: what fails then is the ingest's own error, not the capture jitter."""
    good = total = 0
    for eid in eids:
        truth = _truth(c.raw, eid)
        cap = truth["capture_ns"]
        sched = schedule(cap, truth["slot"]) if "slot" in truth else cap  # the synthetic camera keeps its schedule
        steps = store.steps(eid)
        ticks = steps["time_ns"].to_numpy()
        picked = true_frames(sched, ticks) if judge == "oracle" else steps[f"{c.camera}.frame_index"].to_numpy()
        ok = frame_ok(cap, ticks, picked)
        if judge == "schedule":
            ok |= frame_ok(cap, ticks, picked, sched)
        good += int(ok.sum())
        total += ok.size
    return good / max(total, 1)


def slot_errors(store: Store, c: Corpus, eid: str) -> int:
    """Frames whose fitted slot differs from the true camera frame number (up to one constant)."""
    truth = _truth(c.raw, eid)
    if "slot" in truth:
        true_slot = truth["slot"]
    else:  # the synthetic camera captures on a perfect grid
        cap = truth["capture_ns"]
        true_slot = np.rint((cap - cap[0]) / np.median(np.diff(cap))).astype(np.int64)
    d = store.frames(eid, c.camera)["slot"].to_numpy() - true_slot
    return int(np.count_nonzero(d != np.bincount(d - d.min()).argmax() + d.min()))


def latency_rows(store: Store, c: Corpus) -> list[dict]:
    """Per episode: truth, the latency used and how, the own estimate and its stated standard error."""
    rows = []
    for r in store.episodes().to_pylist():
        eid = r["episode_id"]
        truth = float(_truth(c.raw, eid)["latency_s"])
        own = json.loads((store.root / LATENCY_DIR / f"{eid}.json").read_text())["cameras"][c.camera]
        rows.append({"episode": eid, "robot": r["robot_id"], "truth_ms": truth * 1e3, "used_ms": r["latency_s"] * 1e3,
                     "method": r["latency_method"], "own_ms": _ms(own["latency_s"]), "stderr_ms": _ms(own["stderr_s"]),
                     "confident": own["confident"], "err_ms": (r["latency_s"] - truth) * 1e3})
    return rows


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else seconds * 1e3


def truth_given(c: Corpus, workdir: Path, eids: list[str]) -> Store:
    """The same episodes ingested with each one's true latency in its manifest: the frame choice the
    capture jitter alone allows (the reference for the estimated latencies)."""
    truth = {eid: float(_truth(c.raw, eid)["latency_s"]) * 1e3 for eid in eids}
    raw = mirror(c.raw, eids, workdir / f"truth_given_{c.raw.name}", latency_ms=truth)
    shutil.rmtree(workdir / f"store_truth_{c.raw.name}", ignore_errors=True)
    ingest(raw, workdir / f"store_truth_{c.raw.name}", c.pipeline, qa_plots=False)
    return Store.open(workdir / f"store_truth_{c.raw.name}")


def figures(c: Corpus, t: dict[str, float], store: Store, workdir: Path) -> tuple[dict, list[dict]]:
    rows = latency_rows(store, c)
    main = [r for r in rows if r["episode"].startswith(c.main)]
    conf = [r for r in main if r["confident"]]
    errs = np.array([abs(r["own_ms"] - r["truth_ms"]) for r in conf]) if conf else np.array([np.nan])
    # calibration: every own estimate with a stated standard error, confident or not
    ratios = [abs(r["own_ms"] - r["truth_ms"]) / r["stderr_ms"] for r in rows if r["stderr_ms"]]
    confident = [r["episode"] for r in conf]
    f = {
        "ratio_vs_demux": t["plain"] / t["demux"], "ratio_auto_vs_decode": t["auto"] / t["decode"],
        "confident_share": len(conf) / max(len(main), 1), "median_err_ms": float(np.median(errs)),
        "max_err_ms": float(np.max(errs)), "max_err_over_stderr": float(max(ratios, default=np.nan)),
        "frame_match_confident": frame_match(store, c, confident),
        "frame_match_oracle": frame_match(store, c, confident, judge="oracle"),
        "frame_match_vs_schedule": frame_match(store, c, confident, judge="schedule"),
        "frame_match_all": frame_match(store, c, [r["episode"] for r in rows]),
        "frame_match_truth_latency": frame_match(truth_given(c, workdir, confident), c, confident),
        "slot_errors": sum(slot_errors(store, c, r["episode"]) for r in rows),
        "episodes_per_s_plain": len(rows) / t["plain"],
        "cpu_ratio_vs_demux": t["cpu_plain"] / t["cpu_demux"],
        "cpu_ratio_auto_vs_decode": t["cpu_auto"] / t["cpu_decode"],
    }
    if c.shared:
        shared = [r for r in rows if r["episode"].startswith(c.shared) and r["confident"]]
        pool = [(r["own_ms"] / 1e3, r["stderr_ms"] / 1e3) for r in shared]
        f["aggregate_err_ms"] = abs(aggregate_latency(pool)[0] - SHARED_LATENCY_S) * 1e3 if pool else float("nan")
    return f, rows


def mirror(raw: Path, eids: list[str], out: Path, times: int = 1, latency_ms: dict[str, float] | None = None) -> Path:
    """`times` copies of some episodes under new ids (media hard-linked: inside the episode folder, as
    ingest requires), optionally with the camera latency given in the manifest."""
    if out.exists():
        return out
    for k in range(times):
        for eid in eids:
            dst = out / (f"{eid}_r{k}" if times > 1 else eid)
            dst.mkdir(parents=True)
            for f in (raw / eid).iterdir():
                if f.name != "manifest.json":
                    os.link(f, dst / f.name)
            m = json.loads((raw / eid / "manifest.json").read_text())
            m["episode_id"] = dst.name
            if latency_ms is not None:
                for cam in m["cameras"]:
                    cam["latency_ms"] = latency_ms[eid]
            (dst / "manifest.json").write_text(json.dumps(m))
    return out


def rss_child(raw: Path, out: Path, overrides: dict) -> float:
    """Peak RSS (MiB) of a fresh process that ingests `raw` with latency auto."""
    code = (
        "import resource, sys, json\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from ltdata.config import apply_overrides, load_pipeline\n"
        "from ltdata.stages.ingest import ingest\n"
        f"p = apply_overrides(load_pipeline('language_table_real'), {{**{overrides!r}, 'camera.latency': 'auto'}})\n"
        f"r = ingest({str(raw)!r}, {str(out)!r}, p, qa_plots=False)\n"
        "assert r.rejected_episodes == 0 and r.episodes, r.summary()\n"
        "print(json.dumps(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))\n"
    )
    shutil.rmtree(out, ignore_errors=True)
    res = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return float(res.stdout.strip().splitlines()[-1])


TARGETS = {"ratio_vs_demux": 2.0, "ratio_auto_vs_decode": 1.5, "confident_share": 0.9, "median_err_ms": 4.0,
           "max_err_ms": 10.0, "max_err_over_stderr": 3.0, "aggregate_err_ms": 5.0, "frame_match_confident": 1.0,
           "slot_errors": 0, "rss_ratio": 1.2}
AT_LEAST = {"confident_share", "frame_match_confident"}


def met(name: str, value: float) -> bool:
    target = TARGETS[name]
    return bool(value >= target if name in AT_LEAST else value <= target)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="2 + 2 real-style and 3 synthetic episodes of 30 s")
    ap.add_argument("--workdir", type=Path, default=Path("bench_out/ingest"))
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of every run (the fastest counts)")
    args = ap.parse_args()
    corpora = [realstyle(args.workdir, args.quick), synthetic(args.workdir, args.quick)]
    results: dict[str, dict] = {}
    per_episode: dict[str, list[dict]] = {}
    for c in corpora:
        t, store = timings(c, args.workdir, args.rounds)
        results[c.name], per_episode[c.name] = figures(c, t, store, args.workdir)
        results[c.name].update({f"{k}_s": v for k, v in t.items()})

    rs = corpora[0]
    some = sorted(p.name for p in rs.raw.iterdir() if p.name.startswith(rs.main))[:5]
    rss1, rss4 = (rss_child(mirror(rs.raw, some, args.workdir / f"rss_x{k}", k), args.workdir / f"store_rss{k}",
                            PIPELINE_OVERRIDES) for k in (1, 4))

    print_table(
        "latency per episode (realstyle; own = the episode's own estimate, stderr as stated)",
        [(r["episode"], f"{r['truth_ms']:.1f}", f"{r['own_ms']:.1f}" if r["own_ms"] is not None else "-",
          f"{r['stderr_ms']:.2f}" if r["stderr_ms"] else "-", "yes" if r["confident"] else "no", r["method"],
          f"{r['used_ms']:.1f}", f"{r['err_ms']:+.2f}") for r in per_episode["realstyle"]],
        ("episode", "true ms", "own ms", "stderr ms", "confident", "method", "used ms", "used err ms"),
    )
    header = ("figure", "target", *results)
    names = ["ratio_vs_demux", "ratio_auto_vs_decode", "confident_share", "median_err_ms", "max_err_ms",
             "max_err_over_stderr", "aggregate_err_ms", "frame_match_confident", "frame_match_truth_latency",
             "frame_match_oracle", "frame_match_vs_schedule", "frame_match_all", "slot_errors",
             "episodes_per_s_plain", "cpu_ratio_vs_demux", "cpu_ratio_auto_vs_decode", "demux_s", "plain_s",
             "decode_s", "auto_s"]
    rows = []
    for n in names:
        target = TARGETS.get(n)
        shown = "" if target is None else (f">= {target:g}" if n in AT_LEAST else f"<= {target:g}")
        rows.append((n, shown, *(f"{results[c][n]:.4g}" if n in results[c] else "" for c in results)))
    rows.append(("peak RSS 1x / 4x (MiB)", "<= 1.2x", f"{rss1:.0f} / {rss4:.0f} ({rss4 / rss1:.2f}x)", ""))
    print_table(f"ingest, one worker{' (quick)' if args.quick else ''}", rows, header)

    checks = {f"rs_{n}": met(n, results["realstyle"][n]) for n in TARGETS if n in results["realstyle"]}
    for n in ("ratio_vs_demux", "ratio_auto_vs_decode", "max_err_ms", "frame_match_confident", "slot_errors"):
        checks[f"syn_{n}"] = met(n, results["synthetic"][n])
    checks["rss_ratio"] = met("rss_ratio", rss4 / rss1)
    failed = sorted(k for k, ok in checks.items() if not ok)
    print(f"\nnot met: {', '.join(failed)}" if failed else "\nevery target met")
    figs = {f"{prefix}_{k}": round(v, 4) for prefix, c in (("rs", "realstyle"), ("syn", "synthetic"))
            for k, v in results[c].items() if np.isfinite(v)}
    print(json.dumps({"bench": "ingest", "quick": args.quick, **figs, "rss_1x_mib": round(rss1),
                      "rss_4x_mib": round(rss4), "target": TARGETS, "met": not failed}))


if __name__ == "__main__":
    main()
