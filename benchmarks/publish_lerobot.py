"""`ltdata publish --format lerobot` against LeRobot's own writer and the bare codec floor.

Side by side in one run, from the same store (same 640x360 30 Hz source videos, same overlapping
segments, 5 Hz), identical codec settings everywhere (libsvtav1, yuv420p, g=2, crf=30, preset 12,
320x180, swscale area resize):
  ltdata      publish(), one worker (and two)
  lerobot     decode with PyAV (each source video once, needed frames resized), then
              LeRobotDataset.create / add_frame / save_episode / finalize
  floor       decode the needed frames + resize + encode every episode back to back with one
              encoder per source video (the fewest encoder starts), nothing else
Targets: ltdata (1 worker) <= 1.3x the floor, and >= 4x faster than the LeRobot path.

    python benchmarks/publish_lerobot.py [--quick] [--workdir bench_out/publish_lerobot]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import print_table, timed  # noqa: E402

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("SVT_LOG", "1")

from ltdata import schema  # noqa: E402
from ltdata.config import apply_overrides, load_pipeline  # noqa: E402
from ltdata.executor import LocalExecutor  # noqa: E402
from ltdata.formats import lerobot as lerobot_fmt  # noqa: E402
from ltdata.frames import Resize, iter_frames, read_frames  # noqa: E402
from ltdata.sources.synthetic import generate_corpus  # noqa: E402
from ltdata.stages.ingest import ingest  # noqa: E402
from ltdata.stages.publish import plan_episodes, publish  # noqa: E402
from ltdata.store import SEGMENT_SCHEMA, Store  # noqa: E402

SEG_LEN, SEG_STRIDE = 29, 15  # ~5.8 s demos (the paper's average) overlapping by half


def build_store(workdir: Path, n: int, duration: float) -> Store:
    root = workdir / f"store_{n}x{int(duration)}s"
    if not (root / "segments.parquet").exists():
        shutil.rmtree(root, ignore_errors=True)
        raw = workdir / "raw"
        shutil.rmtree(raw, ignore_errors=True)
        print(f"generating {n} x {duration:g} s 640x360 30 Hz episodes and ingesting ...", flush=True)
        generate_corpus(raw, n, seed=5, duration_s=duration, width=640, height=360, bit_rate=1_000_000)
        ingest(raw, root, pipeline(), qa_plots=False)
        st = Store.open(root)
        rows = []
        for r in st.runs().to_pylist():
            for a in range(0, max(1, r["n_steps"] - SEG_LEN + 1), SEG_STRIDE):
                b = min(r["n_steps"], a + SEG_LEN) - 1
                rows.append(dict(segment_id=f"{r['episode_id']}-{r['run']}-{a}", episode_id=r["episode_id"],
                                 run=r["run"],
                                 first_step=a, last_step=b, n_steps=b - a + 1, start_ns=0, end_ns=0,
                                 instruction_raw=f"push block {a % 7}", instruction=f"push block {a % 7}", annotator="",
                                 label_id="", source_file="", source_row=0, count=1))
        pq.write_table(pa.Table.from_pylist(rows, schema=SEGMENT_SCHEMA), root / "segments.parquet")
    return Store.open(root)


def pipeline():
    return apply_overrides(load_pipeline("language_table_real"), {})


def planned_frames(store: Store):
    """Per store episode: the plan's episodes and their frame indices (dataset order)."""
    plan, _ = plan_episodes(store, "segments", pipeline().publish.validation_share)
    by_src: dict[str, list] = {}
    for p in plan:
        steps = store.steps(p.source)
        run, step = steps.column("run").to_numpy(), steps.column("step").to_numpy()
        sel = np.flatnonzero((run == p.run) & (step >= p.first_step) & (step <= p.last_step))
        by_src.setdefault(p.source, []).append((p, sel, steps))
    return plan, by_src


def decode_needed(store: Store, eid: str, sels, resize: Resize) -> dict[int, np.ndarray]:
    steps = sels[0][2]
    fi = steps.column(schema.frame_index_col("main")).to_numpy()
    need = np.concatenate([fi[sel] for _, sel, _ in sels])
    frames = dict(iter_frames(store.frame_source(eid, "main"), store.frames(eid, "main"), need, resize))
    return {int(k): frames[int(fi[k])] for _, sel, _ in sels for k in sel}


def run_floor(store: Store, out: Path) -> int:
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    _, by_src = planned_frames(store)
    codec, n = lerobot_fmt.VideoCodec(), 0
    for eid, sels in by_src.items():
        frames = decode_needed(store, eid, sels, Resize(320, 180))
        # one encoder per source: the fewest starts
        video = lerobot_fmt.VideoPiece(out / f"{eid}.mp4", 5, 320, 180, codec)
        for _, sel, _ in sels:
            video.start_episode()
            for k in sel:
                video.add(frames[int(k)])
        n += video.close()
    return n


def run_lerobot(store: Store, out: Path) -> int:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    shutil.rmtree(out, ignore_errors=True)
    feats = {schema.lerobot_image_key("main"): {"dtype": "video", "shape": (180, 320, 3),
                                                "names": ["height", "width", "channels"]}}
    for f in schema.VECTOR_FEATURES:
        feats[f.lerobot] = {"dtype": "float32", "shape": f.shape, "names": list(f.names)}
    ds = LeRobotDataset.create("bench/lerobot", fps=5, features=feats, root=out, robot_type="xarm6", use_videos=True,
                               image_writer_threads=2, vcodec="libsvtav1")
    plan, by_src = planned_frames(store)
    n = 0
    for eid, sels in by_src.items():
        frames = decode_needed(store, eid, sels, Resize(320, 180))
        for p, sel, steps in sels:
            vec = {f.lerobot: np.stack(steps.column(f.store).to_numpy(zero_copy_only=False))[sel].astype(np.float32)
                   for f in schema.VECTOR_FEATURES}
            for j, k in enumerate(sel):
                ds.add_frame({schema.lerobot_image_key("main"): frames[int(k)], "task": p.task,
                              **{key: v[j] for key, v in vec.items()}})
                n += 1
            ds.save_episode()
    ds.finalize()
    return n


def video_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*.mp4"))


def dataset_psnr(root: Path, store: Store, episodes: int = 6) -> float:
    """Mean PSNR of published frames against the resized source, over the first episodes."""
    eps = lerobot_fmt.read_episodes(root).to_pylist()[:episodes]
    plan, by_src = planned_frames(store)
    flat = [(p, sel, steps) for sels in by_src.values() for (p, sel, steps) in sels]
    order = {p.key: i for i, p in enumerate(plan)}
    flat.sort(key=lambda x: order[x[0].key])
    key = schema.lerobot_image_key("main")
    vals = []
    for row, (p, sel, steps) in zip(eps, flat):
        fi = steps.column(schema.frame_index_col("main")).to_numpy()[sel]
        want = read_frames(store.frame_source(p.source, "main"), store.frames(p.source, "main"), fi, Resize(320, 180))
        path = root / lerobot_fmt.VIDEO_PATH.format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                           file_index=row[f"videos/{key}/file_index"])
        t0 = row[f"videos/{key}/from_timestamp"]
        got = list(lerobot_fmt.iter_video_frames(path, [t0 + k / 5 for k in range(row["length"])]))
        for a, b in zip(got, want):
            mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
            vals.append(10 * np.log10(255.0**2 / max(mse, 1e-12)))
    return float(np.mean(vals))


def floor_psnr(out: Path, store: Store) -> float:
    _, by_src = planned_frames(store)
    eid, sels = next(iter(by_src.items()))
    frames = decode_needed(store, eid, sels, Resize(320, 180))
    import av

    vals = []
    want = [k for _, sel, _ in sels[:6] for k in sel]
    with av.open(str(out / f"{eid}.mp4")) as c:
        for fr, k in zip(c.decode(video=0), want):
            a, b = fr.to_ndarray(format="rgb24").astype(np.float64), frames[int(k)].astype(np.float64)
            vals.append(10 * np.log10(255.0**2 / max(np.mean((a - b) ** 2), 1e-12)))
    return float(np.mean(vals))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--workdir", type=Path, default=Path("bench_out/publish_lerobot"))
    args = ap.parse_args()
    n, duration = (2, 20.0) if args.quick else (4, 60.0)
    args.workdir.mkdir(parents=True, exist_ok=True)
    store = build_store(args.workdir, n, duration)
    t: dict[str, float] = {}
    outs = {k: args.workdir / k for k in ("ltdata", "ltdata_w2", "lerobot", "floor")}
    for k in ("ltdata", "ltdata_w2"):
        shutil.rmtree(outs[k], ignore_errors=True)
        shutil.rmtree(outs[k].with_name(f".{k}.partial"), ignore_errors=True)
    with timed(t, "floor"):
        frames = run_floor(store, outs["floor"])
    with timed(t, "ltdata"):
        rep = publish(store.root, outs["ltdata"], pipeline(), executor=LocalExecutor(1))
    with timed(t, "ltdata_w2"):
        publish(store.root, outs["ltdata_w2"], pipeline(), executor=LocalExecutor(2))
    with timed(t, "lerobot"):
        lr_frames = run_lerobot(store, outs["lerobot"])
    assert rep.frames == frames == lr_frames, (rep.frames, frames, lr_frames)
    psnr = {"ltdata": dataset_psnr(outs["ltdata"], store), "ltdata_w2": dataset_psnr(outs["ltdata_w2"], store),
            "lerobot": dataset_psnr(outs["lerobot"], store), "floor": floor_psnr(outs["floor"], store)}
    rows = []
    for k, label in (("ltdata", "ltdata publish (1 worker)"), ("ltdata_w2", "ltdata publish (2 workers)"),
                     ("lerobot", "PyAV decode + LeRobotDataset writer"), ("floor", "floor: decode + resize + encode")):
        rows.append((label, f"{frames / t[k]:.1f}", f"{t[k]:.2f}", f"{t[k] / t['floor']:.2f}x", f"{psnr[k]:.1f}",
                     f"{video_bytes(outs[k]):,}"))
    print_table(f"publish {rep.episodes} episodes / {frames} frames from {n} x {duration:g} s 640x360 sources "
                "(libsvtav1 crf 30 g 2 preset 12, 320x180)", rows,
                ("path", "frames/s", "seconds", "vs floor", "PSNR dB", "video bytes"))
    vs_floor = t["ltdata"] / t["floor"]
    speedup = t["lerobot"] / t["ltdata"]
    print(f"\nltdata / floor = {vs_floor:.2f}x (target <= 1.3x); LeRobot path / ltdata = {speedup:.2f}x (target >= 4x)")
    print(json.dumps({"bench": "publish_lerobot", "ltdata_vs_floor": round(vs_floor, 3),
                      "speedup_vs_lerobot": round(speedup, 2),
                      "frames_per_s": round(frames / t["ltdata"], 1), "psnr_db": round(psnr["ltdata"], 1),
                      "target": "ltdata_vs_floor <= 1.3 and speedup_vs_lerobot >= 4",
                      "met": bool(vs_floor <= 1.3 and speedup >= 4)}))


if __name__ == "__main__":
    main()
