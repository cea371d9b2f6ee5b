"""Ingest speed, latency accuracy, frame choice and memory on a fixed generated corpus.

Side by side in one run, one worker, the same decoder threading on both sides:
  plain ingest (configured latency, no pixels)   vs  PyAV merely demuxing the same videos   (target <= 2x)
  ingest --camera-latency auto                   vs  a bare PyAV decode loop of the videos  (target <= 1.5x)
plus max |latency error| over confident episodes (<= 10 ms), fallback share (<= 15 %), ticks whose frame
matches the truth (100 %; within 2 ms of a capture boundary +-1 frame counts), episodes/s, and peak RSS
of a fresh process for 1x and 4x the corpus (RSS(4x) <= 1.2 x RSS(1x)).

    python benchmarks/ingest.py [--quick] [--workdir bench_out/ingest]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, timed  # noqa: E402

from ltdata.config import apply_overrides, load_pipeline  # noqa: E402
from ltdata.sources.synthetic import Truth, generate_corpus  # noqa: E402
from ltdata.stages.ingest import ingest  # noqa: E402
from ltdata.store import Store  # noqa: E402


def corpus(workdir: Path, n: int, duration: float) -> Path:
    raw = workdir / f"raw_{n}x{int(duration)}s"
    done = raw / ".complete"
    if not done.exists():
        shutil.rmtree(raw, ignore_errors=True)
        print(f"generating corpus: {n} episodes x {duration:g} s, 640x360 30 Hz H.264 1 Mbit/s (cached in {raw}) ...", flush=True)
        generate_corpus(raw, n, seed=2024, latency_range=(0.0, 0.3), duration_s=duration, width=640, height=360,
                        bit_rate=1_000_000, jitter_s=0.005, drop_rate=0.02, still_share=0.25)
        done.touch()
    return raw


def replicate(raw: Path, times: int, out: Path) -> Path:
    """`times` copies of the corpus under new episode ids (media symlinked) for the memory check."""
    if out.exists():
        return out
    for k in range(times):
        for ep in sorted(p for p in raw.iterdir() if p.is_dir()):
            dst = out / f"{ep.name}_r{k}"
            dst.mkdir(parents=True)
            for f in ep.iterdir():
                if f.name == "manifest.json":
                    m = json.loads(f.read_text())
                    m["episode_id"] = dst.name
                    (dst / f.name).write_text(json.dumps(m))
                else:
                    (dst / f.name).symlink_to(f.resolve())
    return out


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


def frame_match_share(store: Store, raw: Path) -> float:
    good = total = 0
    for eid in store.episode_ids():
        truth = Truth.load(raw / eid / "truth.npz")
        steps = store.steps(eid)
        ticks = steps["time_ns"].to_numpy()
        picked = steps["main.frame_index"].to_numpy()
        true_idx = np.searchsorted(truth.capture_ns, ticks, side="right") - 1
        near = np.abs(truth.capture_ns[np.clip(true_idx, 0, None)] - ticks) < 2_000_000
        near |= np.abs(truth.capture_ns[np.clip(true_idx + 1, 0, truth.capture_ns.size - 1)] - ticks) < 2_000_000
        ok = (picked == true_idx) | (near & (np.abs(picked - true_idx) <= 1))
        good += int(ok.sum())
        total += ok.size
    return good / max(total, 1)


def rss_child(raw: Path, out: Path) -> float:
    """Peak RSS (MiB) of a fresh process that ingests `raw` with latency auto."""
    code = (
        "import resource, sys, json\n"
        "from ltdata.config import apply_overrides, load_pipeline\n"
        "from ltdata.stages.ingest import ingest\n"
        "p = apply_overrides(load_pipeline('language_table_real'), {'camera.latency': 'auto'})\n"
        f"ingest({str(raw)!r}, {str(out)!r}, p, qa_plots=False)\n"
        "print(json.dumps(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))\n"
    )
    shutil.rmtree(out, ignore_errors=True)
    res = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    return float(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="4 episodes x 20 s")
    ap.add_argument("--workdir", type=Path, default=Path("bench_out/ingest"))
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of demux vs plain ingest (medians)")
    args = ap.parse_args()
    n, dur = (4, 20.0) if args.quick else (20, 60.0)
    raw = corpus(args.workdir, n, dur)
    videos = sorted(raw.glob("*/main.mp4"))
    truths = {p.name: Truth.load(p / "truth.npz") for p in sorted(raw.iterdir()) if p.is_dir()}
    base = load_pipeline("language_table_real")
    auto = apply_overrides(base, {"camera.latency": "auto"})
    t: dict[str, float] = {}

    # warm the page cache and imports so neither side pays for them
    read_all(videos[:1], decode=False), read_all(videos[:1], decode=True)
    ingest(raw, args.workdir / "store_warm", base, qa_plots=False)
    # plain ingest vs demux: interleaved rounds, medians (the machine is shared and noisy)
    rounds: dict[str, list[float]] = {"demux": [], "plain": []}
    for _ in range(args.rounds):
        with timed(t, "demux"):
            read_all(videos, decode=False)
        rounds["demux"].append(t["demux"])
        shutil.rmtree(args.workdir / "store_plain", ignore_errors=True)
        with timed(t, "plain"):
            ingest(raw, args.workdir / "store_plain", base, qa_plots=False)
        rounds["plain"].append(t["plain"])
    t["demux"], t["plain"] = (float(np.median(v)) for v in rounds.values())
    shutil.rmtree(args.workdir / "store_plain_qa", ignore_errors=True)
    with timed(t, "plain_qa"):
        ingest(raw, args.workdir / "store_plain_qa", base, qa_plots=True)
    with timed(t, "decode"):
        read_all(videos, decode=True)
    shutil.rmtree(args.workdir / "store_auto", ignore_errors=True)
    with timed(t, "auto"):
        ingest(raw, args.workdir / "store_auto", auto, qa_plots=False)

    store = Store.open(args.workdir / "store_auto")
    rows = store.episodes().to_pylist()
    errors = {r["episode_id"]: abs(r["latency_s"] - truths[r["episode_id"]].latency_s) * 1e3 for r in rows}
    confident = [r for r in rows if r["latency_method"] == "estimated"]
    max_err = max((errors[r["episode_id"]] for r in confident), default=float("nan"))
    fallback_share = 1 - len(confident) / len(rows)
    match = frame_match_share(store, raw)

    rss1 = rss_child(raw, args.workdir / "store_rss1")
    raw4 = replicate(raw, 4, args.workdir / f"raw_{n}x{int(dur)}s_x4")
    rss4 = rss_child(raw4, args.workdir / "store_rss4")

    r_plain = t["plain"] / t["demux"]
    r_auto = t["auto"] / t["decode"]
    print_table(
        f"ingest: {n} episodes x {dur:g} s, 640x360 30 Hz H.264, one worker",
        [
            (f"PyAV demux only (median of {args.rounds})", f"{t['demux']:.2f}", "", ""),
            (f"ltdata ingest (latency given, no QA PNG; median of {args.rounds})", f"{t['plain']:.2f}", f"{r_plain:.2f}x demux", "<= 2x"),
            ("ltdata ingest (latency given, QA PNG)", f"{t['plain_qa']:.2f}", f"{t['plain_qa'] / t['demux']:.2f}x demux", ""),
            ("PyAV decode loop", f"{t['decode']:.2f}", "", ""),
            ("ltdata ingest --camera-latency auto", f"{t['auto']:.2f}", f"{r_auto:.2f}x decode", "<= 1.5x"),
        ],
        ("run", "seconds", "ratio", "target"),
    )
    print_table(
        "latency estimation (per episode)",
        [(eid, f"{truths[eid].latency_s * 1e3:.1f}", f"{r['latency_s'] * 1e3:.1f}", f"{errors[eid]:.2f}", r["latency_method"])
         for eid, r in ((r["episode_id"], r) for r in rows)],
        ("episode", "true ms", "used ms", "|err| ms", "method"),
    )
    print_table(
        "summary",
        [
            ("max |latency error| (confident)", f"{max_err:.2f} ms", "<= 10 ms"),
            ("fallback share", f"{fallback_share:.0%}", "<= 15 %"),
            ("ticks with the true frame", f"{match:.4%}", "100 %"),
            ("episodes/s (plain, auto)", f"{n / t['plain']:.1f}, {n / t['auto']:.1f}", ""),
            ("peak RSS 1x / 4x (MiB)", f"{rss1:.0f} / {rss4:.0f} ({rss4 / rss1:.2f}x)", "<= 1.2x"),
        ],
        ("figure", "value", "target"),
    )
    met = r_plain <= 2.0 and r_auto <= 1.5 and max_err <= 10 and fallback_share <= 0.15 and match >= 1.0 and rss4 <= 1.2 * rss1
    print(json.dumps({
        "bench": "ingest", "episodes": n, "duration_s": dur, "ratio_vs_demux": round(r_plain, 3),
        "ratio_auto_vs_decode": round(r_auto, 3), "max_latency_err_ms": round(max_err, 3),
        "fallback_share": round(fallback_share, 3), "frame_match": round(match, 6),
        "episodes_per_s": round(n / t["plain"], 2), "rss_1x_mib": round(rss1), "rss_4x_mib": round(rss4),
        "target": {"ratio_vs_demux": 2.0, "ratio_auto_vs_decode": 1.5, "max_latency_err_ms": 10, "fallback_share": 0.15,
                   "frame_match": 1.0, "rss_ratio": 1.2},
        "met": bool(met),
    }))


if __name__ == "__main__":
    main()
