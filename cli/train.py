"""`ltdata train`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from .common import console, out, parse_list, parse_size, progress_bar, user_errors


@user_errors
def train_command(
    dataset: Path = typer.Option(..., "--dataset", "-d", help="A local LeRobot v3.0 dataset directory."),
    out_dir: Path = typer.Option(Path("runs/lava"), "--out", "-o", help="Run directory (checkpoints, metrics, curve)."),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="TOML training config (sections model, loader, text_encoder)."),
    steps: Optional[int] = typer.Option(None, help="Optimizer steps (a resumed run may extend it)."),
    batch_size: Optional[int] = typer.Option(None, help="Samples per loader batch."),
    image_size: Optional[str] = typer.Option(None, help="WIDTHxHEIGHT the policy sees, e.g. 160x90."),
    text_encoder: Optional[str] = typer.Option(None, help="learned | minilm | clip:DIR (a local CLIP text model)."),
    workers: Optional[int] = typer.Option(None, "--workers", "-j", help="DataLoader worker processes."),
    device: Optional[str] = typer.Option(None, help="auto | cpu | cuda."),
    cache_dir: Optional[str] = typer.Option(None, help="Keep decoded frames here (small datasets)."),
    eval_every: Optional[int] = typer.Option(None, help="Evaluate in the simulator every N steps (0 = never)."),
    eval_families: Optional[str] = typer.Option(None, help="Comma-separated task families for --eval-every."),
    eval_episodes: Optional[int] = typer.Option(None, help="Episodes per family for --eval-every."),
    resume: bool = typer.Option(False, help="Continue from OUT/checkpoints/last."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Train the LAVA policy on a LeRobot v3.0 dataset (Adam 1e-3, MSE on normalized actions)."""
    from ltdata.policy.text_encoders import TextEncoderSpec  # torch: imported only when training
    from ltdata.policy.train import load_train_config, train

    cfg = load_train_config(config)
    if steps is not None:
        cfg.steps = steps
    if batch_size is not None:
        cfg.batch_size = batch_size
    if image_size is not None:
        cfg.model.image_width, cfg.model.image_height = parse_size(image_size, "--image-size")
    if text_encoder is not None:
        cfg.text_encoder = TextEncoderSpec.parse(text_encoder)
    if workers is not None:
        cfg.loader.num_workers = workers
    if device is not None:
        cfg.device = device
    if cache_dir is not None:
        cfg.loader.cache_dir = cache_dir
    if eval_every is not None:
        cfg.sim_eval.every = eval_every
    if eval_families is not None:
        cfg.sim_eval.families = parse_list(eval_families)
    if eval_episodes is not None:
        cfg.sim_eval.episodes = eval_episodes
    with progress_bar() as bar:
        task = bar.add_task("training", total=cfg.steps, extra="")

        def on_step(step: int, total: int, loss: float) -> None:
            bar.update(task, completed=step, extra=f"loss {loss:.4f}")

        result = train(dataset, out_dir, cfg, resume=resume, on_step=on_step)
    summary = {"checkpoint": str(result.checkpoint), "steps": result.steps, "train_loss": result.train_loss,
               "val_loss": result.val_loss, "samples_per_s": round(result.samples_per_s, 1)}
    if as_json:
        out.print_json(json.dumps(summary))
    else:
        val = "n/a" if result.val_loss is None else f"{result.val_loss:.4f}"
        console.print(f"[green]trained[/] {result.steps} steps: train loss {result.train_loss:.4f}, val loss {val}, "
                      f"{result.samples_per_s:.1f} samples/s; checkpoint {result.checkpoint}; curve "
                      f"{result.out / 'learning_curve.png'}", highlight=False)
