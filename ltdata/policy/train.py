"""The LAVA training loop: Adam, MSE on z-scored actions, validation, checkpoints, resume, curves.

A run directory holds checkpoints/step_NNNNNN/ (and checkpoints/last, the newest), metrics.jsonl
(one row per logged step, per validation and per in-simulator evaluation) and learning_curve.png. `resume` continues from
checkpoints/last with the same optimizer, counters, RNG and data order, so a resumed run ends
with the weights an uninterrupted one would have (on CPU, where kernels are deterministic).
"""

from __future__ import annotations

import json
import time
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

import numpy as np
import torch

from ..config import load_toml_dataclass
from ..errors import LtdataError
from ..store import atomic_write_bytes, fingerprint
from .checkpoint import PolicyMeta, load_train_state, load_weights, save_checkpoint
from .lava import Lava, LavaConfig
from .loader import LeRobotDatasetInfo, LoaderConfig, WindowStream, make_loader
from .text_encoders import FrozenTextEncoder, TextEncoder, TextEncoderSpec, build_text_encoder, clean_instruction, default_cleaning

Switch = Literal["auto", "on", "off"]


@dataclass
class SimEvalSettings:
    """Periodic `ltdata eval` of the newest weights in the simulator (needs the `sim` extra): a loss
    curve says the fit improves, success per family says the robot does."""

    every: int = 0  # optimizer steps; 0 = off. Each evaluation also writes a checkpoint.
    families: list[str] = field(default_factory=lambda: ["block2block"])
    episodes: int = 10  # per family, seeded: the same scenes at every evaluation
    max_steps: int = 100
    block_set: str = "BLOCK_4"
    workers: int = 1


@dataclass
class TrainConfig:
    """`ltdata train` settings (TOML sections: model, loader, text_encoder); defaults are the paper's
    optimizer with a batch that fits one machine."""

    steps: int = 1000  # optimizer steps
    batch_size: int = 64  # per loader batch; an optimizer step takes grad_accum of them
    grad_accum: int = 1
    lr: float = 1e-3
    val_every: int = 200  # steps; 0 = only at the end
    val_batches: int = 0  # 0 = the whole validation split
    checkpoint_every: int = 500
    log_every: int = 10
    device: str = "auto"  # auto | cpu | cuda[:N]
    amp: Switch = "auto"  # bf16 autocast; auto = on with CUDA
    compile: Switch = "auto"  # torch.compile; auto = on with CUDA
    seed: int = 0
    model: LavaConfig = field(default_factory=LavaConfig)
    loader: LoaderConfig = field(default_factory=LoaderConfig)
    text_encoder: TextEncoderSpec = field(default_factory=TextEncoderSpec)
    sim_eval: SimEvalSettings = field(default_factory=SimEvalSettings)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def load_train_config(path: str | Path | None) -> TrainConfig:
    return TrainConfig() if path is None else load_toml_dataclass(TrainConfig, path, "training config")


@dataclass
class TrainResult:
    out: Path
    checkpoint: Path
    steps: int
    train_loss: float
    val_loss: float | None
    samples_per_s: float


def _switch(value: Switch, cuda: bool) -> bool:
    return cuda if value == "auto" else value == "on"


def _resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise LtdataError(f"device {name!r} asked for but no CUDA GPU is available")
    return torch.device(name)


class Trainer:
    """Owns the model, text encoder, optimizer and the data streams of one run."""

    def __init__(self, dataset: str | Path, out: str | Path, cfg: TrainConfig):
        self.cfg, self.out = cfg, Path(out)
        if cfg.grad_accum < 1 or cfg.batch_size < 1 or cfg.steps < 0:
            raise LtdataError("train: steps >= 0, batch_size >= 1 and grad_accum >= 1 are required")
        self.ds = LeRobotDatasetInfo(dataset, cfg.loader.camera)
        self.device = _resolve_device(cfg.device)
        cuda = self.device.type == "cuda"
        self.amp, self.use_compile = _switch(cfg.amp, cuda), _switch(cfg.compile, cuda)
        torch.manual_seed(cfg.seed)
        self.cleaning = self.ds.info.get("text_cleaning") or default_cleaning()
        self.texts = [clean_instruction(t, self.cleaning) for t in self.ds.tasks]
        self.text: TextEncoder = build_text_encoder(cfg.text_encoder).to(self.device)
        self.table = self.text.encode(self.texts).to(self.device) if isinstance(self.text, FrozenTextEncoder) else None
        self.model = Lava(cfg.model, self.text.dim).to(self.device)
        params = list(self.model.parameters()) + (list(self.text.parameters()) if self.text.trainable else [])
        self.optimizer = torch.optim.Adam(params, lr=cfg.lr)
        self.forward = torch.compile(self.model) if self.use_compile else self.model
        size = (cfg.model.image_height, cfg.model.image_width)
        train_eps, val_eps = self.ds.split(cfg.loader.val_fraction)
        self.train_stream = WindowStream(self.ds, train_eps, cfg.loader, True, size, cfg.model.history)
        self.val_stream = WindowStream(self.ds, val_eps, cfg.loader, False, size, cfg.model.history) if val_eps else None
        self.step, self.epoch, self.batch_in_epoch = 0, 0, 0
        if cfg.sim_eval.every:
            self._check_sim_eval()
        settings = {k: v for k, v in cfg.to_dict().items() if k not in ("steps", "sim_eval")}  # a resume may change these
        self.fingerprint = fingerprint({"train": settings, "dataset": str(self.ds.root)}, [self.ds.fingerprint()])

    # ------------------------------------------------------------------ pieces
    def lang(self, tasks: torch.Tensor) -> torch.Tensor:
        if self.table is not None:
            return self.table[tasks.to(self.device)]
        uniq, inverse = torch.unique(tasks, return_inverse=True)
        return self.text.encode([self.texts[int(i)] for i in uniq])[inverse.to(self.device)]

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        frames = batch["frames"].to(self.device, non_blocking=True)
        target = batch["action"].to(self.device, non_blocking=True)
        ctx = torch.autocast("cuda", dtype=torch.bfloat16) if self.amp else nullcontext()
        with ctx:
            pred = self.forward(frames, self.lang(batch["task"]))
        return torch.nn.functional.mse_loss(pred.float(), target)

    def validate(self) -> float | None:
        if self.val_stream is None:
            return None
        self.model.eval()
        self.text.eval()
        total, n = 0.0, 0
        loader = make_loader(self.val_stream, self.cfg.batch_size, min(self.cfg.loader.num_workers,
                                                                        len(self.val_stream.episodes)))
        with torch.no_grad():
            for i, batch in enumerate(loader):
                if self.cfg.val_batches and i >= self.cfg.val_batches:
                    break
                total += float(self.loss(batch)) * len(batch["action"])
                n += len(batch["action"])
        self.model.train()
        self.text.train()
        return total / max(n, 1)

    def _check_sim_eval(self) -> None:
        try:
            import pybullet  # noqa: F401

            from ..sim.tasks import check_families
        except ImportError as exc:
            raise LtdataError(f"sim_eval.every needs the simulator: pip install 'ltdata[sim]' ({exc})") from None
        check_families(self.cfg.sim_eval.families)
        if self.cfg.sim_eval.episodes < 1 or self.cfg.sim_eval.max_steps < 1:
            raise LtdataError("sim_eval: episodes and max_steps must be at least 1")

    def sim_evaluate(self, checkpoint: Path) -> dict[str, Any]:
        """Success rate and SPL per family of `checkpoint`, run at the dataset's control rate."""
        from ..sim.evaluate import EvalConfig, evaluate

        s = self.cfg.sim_eval
        report = evaluate(EvalConfig(policy=str(checkpoint), families=tuple(s.families), episodes=s.episodes,
                                     max_steps=s.max_steps, block_set=s.block_set, workers=s.workers,
                                     control_rate_hz=self.ds.fps, device=str(self.device)))
        return {"sim_success": {f.family: f.success_rate for f in report.families},
                "sim_spl": {f.family: f.spl for f in report.families}}

    def meta(self) -> PolicyMeta:
        return PolicyMeta(model=self.cfg.model, text_encoder=self.cfg.text_encoder, text_dim=self.text.dim,
                          text_cleaning=self.cleaning, action_stats=self.ds.stats.to_dict(),
                          control_rate_hz=self.ds.fps, camera=self.ds.camera_key, step=self.step,
                          fingerprint=self.fingerprint)

    def save(self) -> Path:
        state = {"optimizer": self.optimizer.state_dict(), "step": self.step, "epoch": self.epoch,
                 "batch_in_epoch": self.batch_in_epoch, "torch_rng": torch.get_rng_state(),
                 "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
                 "fingerprint": self.fingerprint}
        ckpt = self.out / "checkpoints"
        path = save_checkpoint(ckpt / f"step_{self.step:06d}", self.meta(), self.model, self.text, state)
        save_checkpoint(ckpt / "last", self.meta(), self.model, self.text, state)
        return path

    def resume(self) -> None:
        last = self.out / "checkpoints" / "last"
        state = load_train_state(last)
        if state["fingerprint"] != self.fingerprint:
            raise LtdataError(f"{last}: trained with another config or dataset; resume needs the same "
                              "settings (only --steps may change)")
        load_weights(last, self.model, self.text)
        self.optimizer.load_state_dict(state["optimizer"])
        self.step, self.epoch, self.batch_in_epoch = state["step"], state["epoch"], state["batch_in_epoch"]
        torch.set_rng_state(state["torch_rng"])
        if state["cuda_rng"] is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda_rng"])

    # ------------------------------------------------------------------ loop
    def batches(self):
        """Loader batches forever, epoch after epoch, skipping what a resumed run already used."""
        while True:
            self.train_stream.set_epoch(self.epoch)
            loader = make_loader(self.train_stream, self.cfg.batch_size, self.cfg.loader.num_workers,
                                 pin_memory=self.device.type == "cuda")
            skip = self.batch_in_epoch
            for i, batch in enumerate(loader):
                if i < skip:
                    continue
                self.batch_in_epoch = i + 1
                yield batch
            self.epoch, self.batch_in_epoch = self.epoch + 1, 0

    def run(self, resume: bool = False, on_step: Callable[[int, int, float], None] | None = None) -> TrainResult:
        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        metrics_path = self.out / "metrics.jsonl"
        if resume:
            self.resume()
        rows = [r for r in _read_metrics(metrics_path) if r["step"] <= self.step] if resume else []
        self.model.train()
        self.text.train()
        stream = self.batches()
        loss_sum, loss_n, samples, t0 = 0.0, 0, 0, time.perf_counter()
        paused = 0.0  # seconds spent validating, evaluating and saving: not training throughput
        last_loss, val_loss = float("nan"), None
        while self.step < cfg.steps:
            self.optimizer.zero_grad(set_to_none=True)
            step_loss = 0.0
            for _ in range(cfg.grad_accum):
                batch = next(stream)
                loss = self.loss(batch)
                (loss / cfg.grad_accum).backward()
                step_loss += float(loss.detach()) / cfg.grad_accum
                samples += len(batch["action"])
            self.optimizer.step()
            self.step += 1
            loss_sum, loss_n, last_loss = loss_sum + step_loss, loss_n + 1, step_loss
            if on_step:
                on_step(self.step, cfg.steps, step_loss)
            if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                rate = samples / max(time.perf_counter() - t0 - paused, 1e-9)
                rows.append({"step": self.step, "train_loss": loss_sum / loss_n, "samples_per_s": rate})
                loss_sum, loss_n = 0.0, 0
            pause_start = time.perf_counter()
            if (cfg.val_every and self.step % cfg.val_every == 0) or self.step == cfg.steps:
                val_loss = self.validate()
                if val_loss is not None:
                    rows.append({"step": self.step, "val_loss": val_loss})
            sim_due = bool(cfg.sim_eval.every) and self.step % cfg.sim_eval.every == 0
            if sim_due or self.step % cfg.checkpoint_every == 0 or self.step == cfg.steps:
                path = self.save()
                if sim_due:
                    rows.append({"step": self.step, **self.sim_evaluate(path)})
                _write_metrics(metrics_path, rows)
                plot_learning_curve(rows, self.out / "learning_curve.png")
            paused += time.perf_counter() - pause_start
        stream.close()
        rate = samples / max(time.perf_counter() - t0 - paused, 1e-9)
        return TrainResult(self.out, self.out / "checkpoints" / "last", self.step, last_loss, val_loss, rate)


def _read_metrics(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _write_metrics(path: Path, rows: list[dict[str, Any]]) -> None:
    atomic_write_bytes(path, "".join(json.dumps(r) + "\n" for r in rows).encode())


def plot_learning_curve(rows: list[dict[str, Any]], path: Path) -> None:
    """Train and validation MSE against step, log scale; simulator success per family below it."""
    import io

    from matplotlib.figure import Figure  # no pyplot: never touches the caller's backend (notebooks)

    sim_rows = [r for r in rows if "sim_success" in r]
    fig = Figure(figsize=(6, 6 if sim_rows else 3.5), dpi=100)
    axes = fig.subplots(2 if sim_rows else 1, 1, sharex=True, squeeze=False)
    ax = axes[0, 0]
    for key, style in (("train_loss", "-"), ("val_loss", "o-")):
        pts = [(r["step"], r[key]) for r in rows if key in r and np.isfinite(r[key])]
        if pts:
            ax.plot(*zip(*pts), style, label=key.replace("_", " "), markersize=3)
    ax.set_ylabel("MSE (normalized actions)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend()
    if sim_rows:
        ax = axes[1, 0]
        for family in sorted({f for r in sim_rows for f in r["sim_success"]}):
            pts = [(r["step"], r["sim_success"][family]) for r in sim_rows if family in r["sim_success"]]
            ax.plot(*zip(*pts), "o-", label=family, markersize=3)
        ax.set_ylabel("success in the simulator")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
        ax.legend()
    axes[-1, 0].set_xlabel("optimizer step")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(path, buf.getvalue())


def train(dataset: str | Path, out: str | Path, cfg: TrainConfig | None = None, *, resume: bool = False,
          on_step: Callable[[int, int, float], None] | None = None) -> TrainResult:
    return Trainer(dataset, out, cfg or TrainConfig()).run(resume=resume, on_step=on_step)
