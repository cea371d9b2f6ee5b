"""The generalisation check on one GPU, as one short job (< 10 minutes) for a lent device machine:
the paper's LAVA (180x320, conv 32/64/128/256, d_model 128) with bf16 autocast, channels_last and
torch.compile, trained for a fixed wall-clock budget on oracle block2block demonstrations collected
on the machine's CPUs, evaluated on held-out seeds beside random and oracle. Prints samples/s and
success; ends with learning_check's JSON line (device "cuda").

    python benchmarks/gpu_check.py [--minutes 5] [--episodes 400] [--workers 14] [--workdir bench_out/gpu]

Without CUDA it says so, prints its JSON line with met false and exits 2 (the CPU version is
benchmarks/learning_check.py).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=5.0, help="training budget")
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--workers", type=int, default=14, help="CPU processes for collection and evaluation")
    ap.add_argument("--workdir", default="bench_out/gpu")
    args = ap.parse_args()
    import torch

    if not torch.cuda.is_available():
        print("gpu_check: no CUDA device here; run benchmarks/learning_check.py for the CPU check", file=sys.stderr)
        print(json.dumps({"bench": "gpu_check", "device": None, "reason": "no CUDA device", "met": False}))
        raise SystemExit(2)
    print(f"device: {torch.cuda.get_device_name(0)}", flush=True)
    import learning_check

    sys.argv = [sys.argv[0], "--gpu", "--minutes", str(args.minutes), "--episodes", str(args.episodes),
                "--workers", str(args.workers), "--eval-every", "0", "--workdir", args.workdir]
    learning_check.main()


if __name__ == "__main__":
    main()
