"""Training throughput and policy inference latency (CPU with 2 threads; the GPU too when present).

Inference: batch 1, 4-frame history at 180x320, an instruction change every 10 steps (new text,
so its embedding is computed), through `load_policy` (cached visual tokens of earlier frames)
side by side with a naive full 4-frame forward per step. Training: `Trainer` samples/s on a
stock-lerobot-written dataset next to the model alone on in-memory batches (the loader's cost).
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
os.environ.setdefault("USE_TF", "0")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from ltdata.policy.checkpoint import PolicyMeta, load_policy, save_checkpoint  # noqa: E402
from ltdata.policy.lava import Lava, LavaConfig  # noqa: E402
from ltdata.policy.text_encoders import TextEncoderSpec, build_text_encoder, default_cleaning  # noqa: E402
from ltdata.policy.toy_dataset import ToySpec, write_toy_dataset  # noqa: E402
from ltdata.policy.train import TrainConfig, Trainer  # noqa: E402

TEXTS = ["push the red moon to the blue cube", "slide the green star a bit left", "move the yellow pentagon up"]


def percentiles(ms: list[float]) -> tuple[float, float]:
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def inference(device: str, spec: TextEncoderSpec, steps: int, tmp: Path) -> dict[str, float]:
    cfg = LavaConfig()
    text = build_text_encoder(spec)
    model = Lava(cfg, text.dim)
    meta = PolicyMeta(model=cfg, text_encoder=spec, text_dim=text.dim, text_cleaning=default_cleaning(),
                      action_stats={"mean": [0.0, 0.0], "std": [0.03, 0.03]}, control_rate_hz=10.0,
                      camera="observation.images.main", step=0, fingerprint="bench")
    ckpt = save_checkpoint(tmp / f"ckpt-{device}", meta, model, text)
    policy = load_policy(ckpt, device)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (180, 320, 3), dtype=np.uint8) for _ in range(8)]
    naive = policy.model
    lang = policy.text.encode([TEXTS[0]]).to(device)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)

    def run(step_fn) -> list[float]:
        out = []
        for i in range(steps + 10):
            t0 = time.perf_counter()
            step_fn(i)
            sync()
            if i >= 10:  # warm-up
                out.append((time.perf_counter() - t0) * 1e3)
        return out

    policy.reset(TEXTS[0])

    def ours(i: int) -> None:
        if i % 10 == 9:
            policy.set_instruction(f"{TEXTS[i // 10 % 3]} variant {i}")  # a new text: embedded now
        policy.act({"rgb": frames[i % 8]})

    history: list[torch.Tensor] = []

    def full(i: int) -> None:
        with torch.inference_mode():
            f = torch.from_numpy(frames[i % 8]).to(device).permute(2, 0, 1).float().div(255)
            history.append(f)
            window = [history[max(len(history) - 4 + k, 0)] for k in range(4)]
            lng = policy.text.encode([f"{TEXTS[0]} variant {i}"]).to(device) if i % 10 == 9 else lang
            naive(torch.stack(window)[None], lng)

    ours_ms, full_ms = run(ours), run(full)
    (p50, p99), (f50, f99) = percentiles(ours_ms), percentiles(full_ms)
    return {"p50_ms": p50, "p99_ms": p99, "naive_p50_ms": f50, "naive_p99_ms": f99}


def training(device: str, quick: bool, tmp: Path) -> dict[str, float]:
    size = (90, 160) if quick else (180, 320)
    root = tmp / f"ds-{size[0]}"
    if not root.exists():
        write_toy_dataset(root, ToySpec(episodes=6, min_steps=20, max_steps=30, height=size[0], width=size[1]))
    cfg = TrainConfig(steps=2 if quick else 12, batch_size=16, val_every=0, checkpoint_every=10_000, device=device)
    cfg.model.image_height, cfg.model.image_width = size
    cfg.loader.num_workers = 2
    trainer = Trainer(root, tmp / f"run-{device}", cfg)
    result = trainer.run()
    opt = trainer.optimizer
    x = torch.randint(0, 256, (16, 4, 3, *size), dtype=torch.uint8, device=device)
    lang = torch.randn(16, trainer.text.dim, device=device)
    y = torch.randn(16, 2, device=device)
    t0, n = time.perf_counter(), cfg.steps
    for _ in range(n):
        opt.zero_grad()
        torch.nn.functional.mse_loss(trainer.forward(x, lang).float(), y).backward()
        opt.step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    model_only = 16 * n / (time.perf_counter() - t0)
    return {"samples_per_s": result.samples_per_s, "model_only_samples_per_s": model_only,
            "image": f"{size[0]}x{size[1]}"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer steps, 90x160 training; under a minute")
    ap.add_argument("--text-encoder", default="learned", help="learned | minilm | clip:DIR")
    args = ap.parse_args()
    torch.set_num_threads(2)
    spec = TextEncoderSpec.parse(args.text_encoder)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    tmp = Path(tempfile.mkdtemp(prefix="ltdata-bench-train-"))
    results = {}
    try:
        for dev in devices:
            results[dev] = {**inference(dev, spec, 30 if args.quick else 200, tmp), **training(dev, args.quick, tmp)}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"LAVA 180x320 inference, batch 1, 4 frames, text encoder {spec.kind}, instruction change every 10 steps")
    print(f"{'device':<7} {'p50 ms':>8} {'p99 ms':>8} {'naive p50':>10} {'naive p99':>10} {'train samples/s':>16} "
          f"{'model-only':>11} {'train image':>12}")
    for dev, r in results.items():
        print(f"{dev:<7} {r['p50_ms']:>8.1f} {r['p99_ms']:>8.1f} {r['naive_p50_ms']:>10.1f} {r['naive_p99_ms']:>10.1f} "
              f"{r['samples_per_s']:>16.1f} {r['model_only_samples_per_s']:>11.1f} {r['image']:>12}")
    cpu = results["cpu"]
    summary = {"bench": "train", "cpu_p99_ms": round(cpu["p99_ms"], 1), "cpu_p50_ms": round(cpu["p50_ms"], 1),
               "naive_over_cached_p99": round(cpu["naive_p99_ms"] / cpu["p99_ms"], 2),
               "cpu_train_samples_per_s": round(cpu["samples_per_s"], 1), "cpu_threads": 2}
    if "cuda" in results:
        summary.update({"gpu_p99_ms": round(results["cuda"]["p99_ms"], 2),
                        "gpu_train_samples_per_s": round(results["cuda"]["samples_per_s"], 1)})
    summary.update({"target": 100.0, "met": cpu["p99_ms"] <= 100.0})
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
