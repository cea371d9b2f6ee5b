"""Loader throughput: ltdata's window loader vs stock LeRobotDataset with delta_timestamps.

Same dataset (written by stock lerobot's writer), same 4-frame windows + action, same DataLoader
workers and batch size, augmentation and caches off on both sides; one full pass each. The
decoded-frame cache figure (a second pass over a filled cache) is reported separately.
Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402

from ltdata.policy.loader import LeRobotDatasetInfo, LoaderConfig, WindowStream, make_loader  # noqa: E402
from ltdata.policy.toy_dataset import ToySpec, write_toy_dataset  # noqa: E402

HISTORY = 4


def timed_pass(loader) -> tuple[int, float]:
    t0, n = time.perf_counter(), 0
    for batch in loader:
        n += len(batch["action"])
    return n, time.perf_counter() - t0


def stock_loader(root: Path, info: LeRobotDatasetInfo, batch: int, workers: int) -> DataLoader:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dt = [(k - HISTORY + 1) / info.fps for k in range(HISTORY)]
    ds = LeRobotDataset("ltdata/bench", root=root, delta_timestamps={info.camera_key: dt, "action": [0.0]},
                        video_backend="torchcodec")
    return DataLoader(ds, batch_size=batch, shuffle=True, num_workers=workers, drop_last=True,
                      generator=torch.Generator().manual_seed(0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="small dataset, finishes in under a minute")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args()
    spec = (ToySpec(episodes=6, min_steps=25, max_steps=35, height=90, width=160) if args.quick
            else ToySpec(episodes=16, min_steps=40, max_steps=60, height=180, width=320))
    tmp = Path(tempfile.mkdtemp(prefix="ltdata-bench-loader-"))
    try:
        root = write_toy_dataset(tmp / "ds", spec)
        info = LeRobotDatasetInfo(root)
        size = (spec.height, spec.width)
        n_stock, t_stock = timed_pass(stock_loader(root, info, args.batch_size, args.workers))
        cfg = LoaderConfig(augment=False, num_workers=args.workers, shuffle_buffer=1024)
        ours = WindowStream(info, info.episodes, cfg, True, size, HISTORY)
        n_ours, t_ours = timed_pass(make_loader(ours, args.batch_size, args.workers))
        cached_cfg = LoaderConfig(augment=False, num_workers=args.workers, shuffle_buffer=1024,
                                  cache_dir=str(tmp / "cache"))
        cached = WindowStream(info, info.episodes, cached_cfg, True, size, HISTORY)
        timed_pass(make_loader(cached, args.batch_size, args.workers))  # fills the cache
        n_cached, t_cached = timed_pass(make_loader(cached, args.batch_size, args.workers))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rows = [("stock LeRobotDataset + delta_timestamps", n_stock / t_stock),
            ("ltdata WindowStream", n_ours / t_ours),
            ("ltdata WindowStream, decoded-frame cache", n_cached / t_cached)]
    print(f"{spec.episodes} episodes, {n_stock} / {n_ours} / {n_cached} items (full batches) of {HISTORY} frames "
          f"at {spec.height}x{spec.width}, "
          f"batch {args.batch_size}, {args.workers} workers")
    print(f"{'loader':<44} {'items/s':>10} {'vs stock':>9}")
    for name, rate in rows:
        print(f"{name:<44} {rate:>10.1f} {rate / rows[0][1]:>8.1f}x")
    speedup = rows[1][1] / rows[0][1]
    print(json.dumps({"bench": "loader", "speedup_vs_lerobot": round(speedup, 2),
                      "cached_speedup_vs_lerobot": round(rows[2][1] / rows[0][1], 2),
                      "items_per_s": round(rows[1][1], 1), "stock_items_per_s": round(rows[0][1], 1),
                      "image": f"{spec.height}x{spec.width}", "target": 5.0, "met": speedup >= 5.0}))


if __name__ == "__main__":
    main()
