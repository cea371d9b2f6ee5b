"""The LAVA training loop: Adam, MSE on z-scored actions, validation, checkpoints, resume, curves.

A run directory holds checkpoints/step_NNNNNN/ (and checkpoints/last, the newest), metrics.jsonl
(one row every log_every steps, per validation and per in-simulator evaluation, appended as it
happens), tensorboard/ event files and learning_curve.png. `resume` continues from
checkpoints/last with the same optimizer, counters, RNG and data order, so a resumed run ends
with the weights an uninterrupted one would have (on CPU, where kernels are deterministic).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..config import load_toml_dataclass
from ..errors import InputError, LtdataError
from ..extras import require_extra, torch
from ..files import atomic_write_bytes, fingerprint
from .checkpoint import PolicyMeta, load_train_state, load_weights, save_checkpoint
from .lava import Lava, LavaConfig
from .loader import LeRobotDatasetInfo, LoaderConfig, WindowStream, make_loader
from .metrics import METRICS_FILE, MetricsLog, read_metrics
from .text_encoders import (
    FrozenTextEncoder,
    TextEncoder,
    TextEncoderSpec,
    build_text_encoder,
    clean_instruction,
    default_cleaning,
)

Switch = Literal["auto", "on", "off"]
# TrainConfig keys a resumed run may change: they touch neither the weights nor the data order
RESUMABLE = ("steps", "sim_eval", "log_every", "tensorboard", "wandb_project", "time_budget_s", "stop_loss")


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
    time_budget_s: float = 0.0  # > 0: stop (and save) once training has run this long, pauses included
    stop_loss: float = 0.0  # > 0: stop (and save) at the first logged training loss below it
    batch_size: int = 64  # per loader batch; an optimizer step takes grad_accum of them
    grad_accum: int = 1
    lr: float = 1e-3
    # "constant" (the paper's) or "cosine": after warmup_steps of linear warm-up, lr falls along a half
    # cosine to 0 at `steps` (a fit to a few episodes settles instead of bouncing at the full rate)
    lr_schedule: Literal["constant", "cosine"] = "constant"
    warmup_steps: int = 0
    val_every: int = 200  # steps; 0 = only at the end
    val_batches: int = 20  # batches per validation: the same bounded sample each time; 0 = the whole split
    checkpoint_every: int = 500
    log_every: int = 10  # steps between log lines and metrics.jsonl rows (mean loss, samples/s, ETA)
    tensorboard: bool = True  # event files in OUT/tensorboard (the tensorboard package, `train` extra)
    wandb_project: str = ""  # "" = off; else log to this W&B project when the wandb package is installed
    device: str = "auto"  # auto | cpu | cuda[:N]
    amp: Switch = "auto"  # bf16 autocast; auto = on with CUDA
    compile: Switch = "auto"  # torch.compile; auto = on with CUDA
    channels_last: Switch = "auto"  # conv weights (so the convs) in NHWC; auto = on with CUDA (tensor cores)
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
        if cfg.grad_accum < 1 or cfg.batch_size < 1 or cfg.steps < 0 or cfg.warmup_steps < 0:
            raise LtdataError("train: steps >= 0, warmup_steps >= 0, batch_size >= 1 and grad_accum >= 1 are required")
        if cfg.lr_schedule not in ("constant", "cosine"):
            raise LtdataError(f"train: lr_schedule {cfg.lr_schedule!r} is not constant or cosine")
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
        if _switch(cfg.channels_last, cuda):
            self.model = self.model.to(memory_format=torch.channels_last)
        params = list(self.model.parameters()) + (list(self.text.parameters()) if self.text.trainable else [])
        self.optimizer = torch.optim.Adam(params, lr=cfg.lr)
        self.forward = torch.compile(self.model) if self.use_compile else self.model
        size = (cfg.model.image_height, cfg.model.image_width)
        train_eps, val_eps = self.ds.split(cfg.loader.val_fraction)
        self.train_stream = WindowStream(self.ds, train_eps, cfg.loader, True, size, cfg.model.history)
        self.val_stream = WindowStream(self.ds, val_eps, cfg.loader, False, size,
                                       cfg.model.history) if val_eps else None
        self.step, self.epoch, self.batch_in_epoch = 0, 0, 0
        if cfg.sim_eval.every:
            self._check_sim_eval()
        settings = {k: v for k, v in cfg.to_dict().items() if k not in RESUMABLE}  # a resume may change these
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
        require_extra("pybullet", "sim", "sim_eval.every (evaluation in the simulator)")
        from ..sim.tasks import check_families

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
                          fingerprint=self.fingerprint, frame_size=self.ds.video_size)

    def save(self) -> Path:
        # Tensors and plain containers only (RNG states are uint8 tensors): loadable with weights_only=True.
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
        state = load_train_state(last, self.fingerprint)  # fingerprint first, then a restricted load
        load_weights(last, self.model, self.text)
        try:
            self.optimizer.load_state_dict(state["optimizer"])
            torch.set_rng_state(state["torch_rng"])
            if state.get("cuda_rng") is not None and torch.cuda.is_available():
                torch.cuda.set_rng_state_all(state["cuda_rng"])
        except (ValueError, KeyError, TypeError, RuntimeError) as exc:
            raise LtdataError(f"{last}: the optimizer or RNG state does not fit this run: {exc}") from None
        self.step, self.epoch, self.batch_in_epoch = state["step"], state["epoch"], state["batch_in_epoch"]

    # ------------------------------------------------------------------ loop
    def batches(self):
        """Loader batches forever, epoch after epoch, skipping what a resumed run already used."""
        while True:
            self.train_stream.set_epoch(self.epoch)
            loader = make_loader(self.train_stream, self.cfg.batch_size, self.cfg.loader.num_workers,
                                 pin_memory=self.device.type == "cuda")
            skip, seen = self.batch_in_epoch, 0
            for i, batch in enumerate(loader):
                seen = i + 1
                if i < skip:
                    continue
                self.batch_in_epoch = i + 1
                yield batch
            if not seen:  # an epoch without one full batch would loop here forever, silently
                windows = sum(e.length for e in self.train_stream.episodes)
                raise InputError(f"{self.ds.root}: the training split ({len(self.train_stream.episodes)} episode(s), "
                                 f"{windows} samples) does not fill one batch of {self.cfg.batch_size} (per loader "
                                 "worker); lower --batch-size or --workers, or train on more data")
            self.epoch, self.batch_in_epoch = self.epoch + 1, 0

    def run(self, resume: bool = False, on_step: Callable[[int, int, float], None] | None = None,
            on_row: Callable[[dict[str, Any]], None] | None = None,
            say: Callable[[str], None] | None = None) -> TrainResult:
        """Train to `cfg.steps`; every metrics row (train every log_every steps, validation every val_every,
        simulator evaluations) goes to metrics.jsonl at once, to TensorBoard/W&B and to `on_row`."""
        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        if resume:
            self.resume()
        kept = [r for r in read_metrics(self.out / METRICS_FILE) if r["step"] <= self.step] if resume else []
        log = MetricsLog(self.out, kept, tensorboard=cfg.tensorboard, wandb_project=cfg.wandb_project,
                         config=cfg.to_dict(), on_row=on_row, say=say)
        try:
            self._loop(log, on_step)
        finally:
            log.close()
        last = {k: next((r[k] for r in reversed(log.rows) if k in r), None)
                for k in ("train_loss", "val_loss", "samples_per_s")}
        return TrainResult(self.out, self.out / "checkpoints" / "last", self.step,
                           float("nan") if last["train_loss"] is None else last["train_loss"], last["val_loss"],
                           last["samples_per_s"] or 0.0)

    def _loop(self, log: MetricsLog, on_step: Callable[[int, int, float], None] | None) -> None:
        cfg = self.cfg
        self.model.train()
        self.text.train()
        stream = self.batches()
        first_step, t_start = self.step, time.perf_counter()
        window = _Window()
        while self.step < cfg.steps:
            self.optimizer.zero_grad(set_to_none=True)
            step_loss = 0.0
            for _ in range(cfg.grad_accum):
                batch = next(stream)
                loss = self.loss(batch)
                (loss / cfg.grad_accum).backward()
                step_loss += float(loss.detach()) / cfg.grad_accum
                window.samples += len(batch["action"])
            for group in self.optimizer.param_groups:
                group["lr"] = learning_rate(cfg, self.step)
            self.optimizer.step()
            self.step += 1
            window.loss_sum, window.steps = window.loss_sum + step_loss, window.steps + 1
            if on_step:
                on_step(self.step, cfg.steps, step_loss)
            logging = self.step % cfg.log_every == 0
            mean_loss = window.loss_sum / window.steps
            out_of_time = bool(cfg.time_budget_s) and time.perf_counter() - t_start >= cfg.time_budget_s
            small = bool(cfg.stop_loss) and logging and mean_loss < cfg.stop_loss
            last = self.step == cfg.steps or out_of_time or small
            if logging or last:
                per_step = (time.perf_counter() - t_start) / (self.step - first_step)  # pauses included: a true ETA
                log.add({"step": self.step, "train_loss": mean_loss,
                         "samples_per_s": window.rate(), "eta_s": round(per_step * (cfg.steps - self.step), 1)})
                window = _Window()
            pause_start = time.perf_counter()
            if (cfg.val_every and self.step % cfg.val_every == 0) or last:
                val_loss = self.validate()
                if val_loss is not None:
                    log.add({"step": self.step, "val_loss": val_loss})
            sim_due = bool(cfg.sim_eval.every) and self.step % cfg.sim_eval.every == 0
            if sim_due or self.step % cfg.checkpoint_every == 0 or last:
                path = self.save()
                if sim_due:
                    log.add({"step": self.step, **self.sim_evaluate(path)})
                plot_learning_curve(log.rows, self.out / "learning_curve.png")
            window.paused += time.perf_counter() - pause_start
            if last:
                break
        stream.close()


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """The rate of optimizer step `step` (0-based): a function of the step alone, so a resumed run
    continues the schedule where it stopped."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if cfg.lr_schedule == "constant":
        return cfg.lr
    span = max(cfg.steps - cfg.warmup_steps, 1)
    return cfg.lr * 0.5 * (1.0 + math.cos(math.pi * min(step - cfg.warmup_steps, span) / span))


@dataclass
class _Window:
    """The steps since the last log row: their mean loss and training throughput (pauses excluded)."""

    loss_sum: float = 0.0
    steps: int = 0
    samples: int = 0
    paused: float = 0.0  # seconds spent validating, evaluating and saving
    t0: float = field(default_factory=time.perf_counter)

    def rate(self) -> float:
        return round(self.samples / max(time.perf_counter() - self.t0 - self.paused, 1e-9), 1)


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
          on_step: Callable[[int, int, float], None] | None = None,
          on_row: Callable[[dict[str, Any]], None] | None = None,
          say: Callable[[str], None] | None = None) -> TrainResult:
    return Trainer(dataset, out, cfg or TrainConfig()).run(resume=resume, on_step=on_step, on_row=on_row, say=say)
