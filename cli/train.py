"""`ltdata train`."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

from ltdata.config import Override, apply_overrides, gather_overrides
from ltdata.extras import require_extra

from .common import console, out, parse_list, parse_size, print_overrides, progress_bar, user_errors


@user_errors
def train_command(
    dataset: Path = typer.Option(..., "--dataset", "-d", help="A local LeRobot v3.0 dataset directory."),
    out_dir: Path = typer.Option(Path("runs/lava"), "--out", "-o", help="Run directory (checkpoints, metrics, curve)."),
    config: Path | None = typer.Option(None, "--config", "-c",
                                       help="TOML training config (sections model, loader, text_encoder)."),
    steps: int | None = typer.Option(None, help="Optimizer steps (a resumed run may extend it)."),
    batch_size: int | None = typer.Option(None, help="Samples per loader batch."),
    image_size: str | None = typer.Option(None, help="WIDTHxHEIGHT the policy sees, e.g. 160x90."),
    text_encoder: str | None = typer.Option(None, help="learned | minilm | clip:DIR (a local CLIP text model)."),
    workers: int | None = typer.Option(None, "--workers", "-j", help="DataLoader worker processes."),
    device: str | None = typer.Option(None, help="auto | cpu | cuda."),
    cache_dir: str | None = typer.Option(None, help="Keep decoded frames here (small datasets)."),
    log_every: int | None = typer.Option(None, help="Steps between log lines and metrics.jsonl rows."),
    val_every: int | None = typer.Option(None, help="Steps between validations (0 = only at the end)."),
    val_batches: int | None = typer.Option(None, help="Batches per validation (0 = the whole validation split)."),
    wandb: str | None = typer.Option(None, "--wandb", help="Also log to this W&B project (if wandb is installed)."),
    eval_every: int | None = typer.Option(None, help="Evaluate in the simulator every N steps (0 = never)."),
    eval_families: str | None = typer.Option(None, help="Comma-separated task families for --eval-every."),
    eval_episodes: int | None = typer.Option(None, help="Episodes per family for --eval-every."),
    resume: bool = typer.Option(False, help="Continue from OUT/checkpoints/last."),
    set_: list[str] = typer.Option([], "--set", help="Override any training value: key=value or section.key=value."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Train the LAVA policy on a LeRobot v3.0 dataset (Adam 1e-3, MSE on normalized actions)."""
    require_extra("torch", "train", "ltdata train")
    from ltdata.policy.text_encoders import TextEncoderSpec  # torch: imported only when training
    from ltdata.policy.train import load_train_config, train

    width, height = parse_size(image_size, "--image-size") if image_size else (None, None)
    encoder = TextEncoderSpec.parse(text_encoder) if text_encoder else None
    overrides = gather_overrides(set_, [
        Override("steps", steps, "--steps"), Override("batch_size", batch_size, "--batch-size"),
        Override("model.image_width", width, "--image-size"), Override("model.image_height", height, "--image-size"),
        Override("text_encoder.kind", encoder and encoder.kind, "--text-encoder"),
        Override("text_encoder.path", encoder and encoder.path, "--text-encoder"),
        Override("loader.num_workers", workers, "--workers"), Override("device", device, "--device"),
        Override("loader.cache_dir", cache_dir, "--cache-dir"), Override("log_every", log_every, "--log-every"),
        Override("val_every", val_every, "--val-every"), Override("val_batches", val_batches, "--val-batches"),
        Override("wandb_project", wandb, "--wandb"), Override("sim_eval.every", eval_every, "--eval-every"),
        Override("sim_eval.families", None if eval_families is None else parse_list(eval_families), "--eval-families"),
        Override("sim_eval.episodes", eval_episodes, "--eval-episodes"),
    ])
    cfg = apply_overrides(load_train_config(config), overrides, where="training config (with overrides)")
    result = _run(train, dataset, out_dir, cfg, resume, as_json)
    summary = {"checkpoint": str(result.checkpoint), "steps": result.steps, "train_loss": result.train_loss,
               "val_loss": result.val_loss, "samples_per_s": result.samples_per_s,
               "metrics": str(result.out / "metrics.jsonl"), "overrides": [o.to_dict() for o in overrides]}
    if as_json:
        out.print_json(json.dumps(summary))
        return
    val = "n/a" if result.val_loss is None else f"{result.val_loss:.4g}"
    console.print(f"[green]trained[/] {result.steps} steps: train loss {result.train_loss:.4g} (mean since the "
                  f"previous log line), validation loss {val}, {result.samples_per_s:.1f} samples/s; checkpoint "
                  f"{result.checkpoint}; metrics {summary['metrics']}; curve {result.out / 'learning_curve.png'}",
                  highlight=False, soft_wrap=True)
    print_overrides(overrides)


def _run(train: Callable[..., Any], dataset: Path, out_dir: Path, cfg: Any, resume: bool, as_json: bool) -> Any:
    """The training run under a progress bar; each metrics row is a log line (not with --json)."""
    with progress_bar() as bar:
        task = bar.add_task("training", total=cfg.steps, extra="")

        def on_step(step: int, total: int, loss: float) -> None:
            bar.update(task, completed=step, extra=f"loss {loss:.4g}")

        def on_row(row: dict[str, Any]) -> None:
            if not as_json:
                console.print(row_line(row, cfg.steps), highlight=False, soft_wrap=True)

        return train(dataset, out_dir, cfg, resume=resume, on_step=on_step, on_row=on_row,
                     say=lambda s: console.print(s, highlight=False, soft_wrap=True))


def row_line(row: dict[str, Any], total: int) -> str:
    """One plain log line per metrics.jsonl row: readable in a terminal and in a log file alike."""
    head = f"step {row['step']}/{total}"
    if "train_loss" in row:
        return (f"{head}  loss {row['train_loss']:.4g}  {row['samples_per_s']:.1f} samples/s  "
                f"ETA {duration_text(row['eta_s'])}")
    if "val_loss" in row:
        return f"{head}  validation loss {row['val_loss']:.4g}"
    per_family = ", ".join(f"{f} {rate:.0%} (SPL {row['sim_spl'][f]:.3f})" for f, rate in row["sim_success"].items())
    return f"{head}  simulator success: {per_family}"


def duration_text(seconds: float) -> str:
    """45 -> '45s', 185 -> '3m05s', 3720 -> '1h02m'."""
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"
