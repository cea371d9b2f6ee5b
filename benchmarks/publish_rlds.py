"""RLDS writing: ltdata's writer with 2 workers vs. a plain single-process TFDS GeneratorBasedBuilder.

Both sides get the same pre-decoded 180x320 frames (a memory-mapped .npy both read), the same
JPEG encoder and quality (``ltdata.formats.rlds.encode_jpeg``, q95) and the same features
(``rlds.build_features``). Figure: steps/s end to end (ltdata's time includes starting its worker
processes), the median of ``--rounds`` interleaved rounds (the machine may be shared: interleaving
exposes both sides to the same load). Printed beside it: CPU ms/step (all processes of a side; it
does not depend on the load) and the cores a side got (CPU seconds / wall seconds). With Linux's
sched_autogroup (on here) the CPU is shared between sessions, not processes: while another session
is busy, the two workers together get what one process gets, and no parallel speedup can show.
"Equal output": both datasets, read back with TFDS, hold the same decoded steps in the same order.
TensorFlow is imported before either side is timed.

    .venv/bin/python benchmarks/publish_rlds.py [--quick] [--workers 2] [--rounds 3]
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ltdata import schema  # noqa: E402
from ltdata.formats import rlds  # noqa: E402

H, W = 180, 320
POOL = 64  # distinct frames; step k of episode e shows frame (7 e + k) % POOL
TARGET = 1.8


def make_frames(path: Path) -> None:
    """Board-like pictures: smooth shading, a few coloured blocks, mild sensor noise."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    frames = np.empty((POOL, H, W, 3), np.uint8)
    for i in range(POOL):
        img = np.stack([120 + 40 * np.sin(x / 50 + i / 9), 110 + 30 * np.cos(y / 40), 100 + 0.1 * x], -1)
        for b in range(8):
            cx, cy = (40 + 30 * b + 3 * i) % W, (30 + 17 * b + 2 * i) % H
            img[max(cy - 9, 0):cy + 9, max(cx - 9, 0):cx + 9] = [(b * 50) % 255, (b * 90) % 255, (b * 130) % 255]
        frames[i] = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
    np.save(path, frames)


def episode(item: tuple[str, int, int]) -> rlds.RldsEpisode:
    """Episode `e` of `n` steps, frames read from the shared .npy (runs inside ltdata's workers too)."""
    path, e, n = item
    frames = np.load(path, mmap_mode="r")
    idx = [(7 * e + k) % POOL for k in range(n)]
    k = np.arange(n, dtype=np.float64)[:, None]
    vec = np.hstack([0.3 + 0.001 * k, -0.1 + 0.002 * k + e * 1e-3])
    return rlds.RldsEpisode("train", {"rgb": np.asarray(frames[idx])},
                            {schema.EFFECTOR.store: vec, schema.EFFECTOR_TARGET.store: vec + 0.01,
                             schema.ACTION.store: np.full((n, 2), 0.01)},
                            [f"push block {e % 8} to the left"] * n, True, {"episode_id": f"ep{e:05d}"})


def baseline_builder(spec: rlds.RldsSpec, items: list[tuple[str, int, int]]):
    import tensorflow_datasets as tfds

    class PlainBuilder(tfds.core.GeneratorBasedBuilder):
        """What a TFDS user writes: one process, the same features and encoder, input order kept."""

        VERSION = tfds.core.Version(spec.version)
        disable_shuffling = True

        def _info(self):
            return tfds.core.DatasetInfo(builder=self, features=rlds.build_features(spec))

        def _split_generators(self, dl_manager):
            return {"train": self._generate_examples()}

        def _generate_examples(self):
            for item in items:
                ep = episode(item)
                n = ep.n_steps
                flags = rlds.step_flags(n, ep.completed)
                instr = rlds.instruction_array(ep.instructions[0])
                steps = []
                effector, target = ep.vectors[schema.EFFECTOR.store], ep.vectors[schema.EFFECTOR_TARGET.store]
                for i in range(n):
                    steps.append({
                        "observation": {"rgb": rlds.encode_jpeg(ep.images["rgb"][i], spec.jpeg_quality),
                                        "effector_translation": effector[i].astype(np.float32),
                                        "effector_target_translation": target[i].astype(np.float32),
                                        "instruction": instr},
                        "action": ep.vectors[schema.ACTION.store][i].astype(np.float32),
                        schema.RLDS_LANGUAGE: ep.instructions[i], **{k: v[i] for k, v in flags.items()}})
                meta = {k: {"text": "", "int": 0, "float": 0.0}[kind] for k, kind in rlds.EPISODE_METADATA.items()}
                meta["episode_id"] = ep.metadata["episode_id"]
                yield ep.metadata["episode_id"], {"steps": steps, "episode_metadata": meta,
                                                  "episode_id": ep.metadata["episode_id"]}

    return PlainBuilder


def decoded_steps(ds_dir: Path) -> dict[bytes, list[str]]:
    """Per episode id, a digest of each decoded step (rgb, action, effector), steps in order.

    Episodes are matched by id: TFDS' own builder picks its episode order itself."""
    import hashlib

    import tensorflow_datasets as tfds

    ds = tfds.builder_from_directory(str(ds_dir)).as_dataset(split="train", shuffle_files=False)
    out: dict[bytes, list[str]] = {}
    for ep in ds:
        digests = []
        for st in tfds.as_numpy(ep["steps"]):
            h = hashlib.blake2b(digest_size=16)
            for a in (st["observation"]["rgb"], st["action"], st["observation"]["effector_translation"]):
                h.update(np.ascontiguousarray(a).tobytes())
            digests.append(h.hexdigest())
        out[ep["episode_metadata"]["episode_id"].numpy()] = digests
    return out


def timed(fn) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process and of its finished children) of fn()."""
    c0, t0 = os.times(), time.perf_counter()
    fn()
    wall, c1 = time.perf_counter() - t0, os.times()
    return wall, (c1.user - c0.user) + (c1.system - c0.system) + (c1.children_user - c0.children_user) + (
        c1.children_system - c0.children_system)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=0, help="interleaved rounds (default: 2 with --quick, else 3)")
    args = ap.parse_args()
    n_eps, n_steps = (24, 40) if args.quick else (120, 50)
    rounds = args.rounds or (2 if args.quick else 3)
    import tensorflow as tf  # noqa: F401  (imported before timing either side)

    work = Path(tempfile.mkdtemp(prefix="bench_rlds_"))
    try:
        frames = work / "frames.npy"
        make_frames(frames)
        items = [(str(frames), e, n_steps) for e in range(n_eps)]
        total = n_eps * n_steps
        base_spec = rlds.RldsSpec("plain_tfds_rlds", "1.0.0", W, H, ("rgb",), 5.0)
        ours_spec = rlds.RldsSpec("ltdata_rlds", "1.0.0", W, H, ("rgb",), 5.0)
        plain = baseline_builder(base_spec, items)
        times: dict[str, list[tuple[float, float]]] = {"base": [], "ours": []}
        for r in range(rounds):
            last = r == rounds - 1
            builder = plain(data_dir=str(work / f"base{r}"))
            times["base"].append(timed(builder.download_and_prepare))
            times["ours"].append(timed(functools.partial(rlds.write_dataset, work / f"ours{r}", ours_spec, items,
                                                         episode, workers=args.workers)))
            if not last:  # keep the disk small; the last round's datasets are compared
                shutil.rmtree(work / f"base{r}")
                shutil.rmtree(work / f"ours{r}")

        base_dir = Path(builder.data_dir)
        ours_dir = work / f"ours{rounds - 1}" / "ltdata_rlds" / "1.0.0"
        base_steps, ours_steps = decoded_steps(base_dir), decoded_steps(ours_dir)
        n_cmp = sum(len(v) for v in ours_steps.values())
        equal = base_steps == ours_steps and n_cmp == total
        size = lambda d: sum(p.stat().st_size for p in d.iterdir() if "-of-" in p.name)  # noqa: E731
        t_base, t_ours = (statistics.median(w for w, _ in times[k]) for k in ("base", "ours"))
        cpu = {k: statistics.median(c for _, c in v) * 1e3 / total for k, v in times.items()}
        cores = {k: statistics.median(c / w for w, c in v) for k, v in times.items()}
        base_sps, ours_sps = total / t_base, total / t_ours
        ratio = ours_sps / base_sps
        print(f"{'writer':<40} {'steps':>7} {'seconds':>8} {'steps/s':>9} {'CPU ms/step':>12} {'cores':>6} {'MB':>7}")
        print(f"{'TFDS GeneratorBasedBuilder (1 process)':<40} {total:>7} {t_base:>8.2f} {base_sps:>9.0f} "
              f"{cpu['base']:>12.3f} {cores['base']:>6.2f} {size(base_dir) / 1e6:>7.1f}")
        print(f"{f'ltdata rlds.write_dataset ({args.workers} workers)':<40} {total:>7} {t_ours:>8.2f} {ours_sps:>9.0f} "
              f"{cpu['ours']:>12.3f} {cores['ours']:>6.2f} {size(ours_dir) / 1e6:>7.1f}")
        per_round = [round(b[0] / o[0], 2) for b, o in zip(times["base"], times["ours"])]
        print(f"ratio {ratio:.2f}x (median of {rounds} interleaved rounds; per round {per_round}; load average "
              f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs); equal output (same decoded steps, same order per "
              f"episode): {equal} ({n_cmp} steps compared); {H}x{W} JPEG q{ours_spec.jpeg_quality}")
        print(json.dumps({"bench": "publish_rlds", "speedup_vs_tfds_builder": round(ratio, 3), "steps": total,
                          "workers": args.workers, "rounds": rounds,
                          "cores_used": {k: round(v, 2) for k, v in cores.items()},
                          "cpu_ms_per_step": {k: round(v, 3) for k, v in cpu.items()},
                          "equal_output": bool(equal), "target": TARGET,
                          "met": bool(equal and ratio >= TARGET)}))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
