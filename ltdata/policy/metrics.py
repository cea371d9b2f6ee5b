"""Where a training run's numbers go: metrics.jsonl, TensorBoard, optionally W&B, and the caller.

Every row (train loss every `log_every` steps, validation, in-simulator evaluation) is appended to
metrics.jsonl the moment it exists, so a run watched from a log file or killed half-way still has
its curve; a crash can tear at most the last line, which `read_metrics` skips. The same row goes to
TensorBoard event files (torch's SummaryWriter; TensorFlow is never imported for it) and to W&B
when a project is named and the `wandb` package is importable.
"""

from __future__ import annotations

import json
import sys
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..extras import require_extra
from ..files import atomic_write_bytes

METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"
# metrics.jsonl key -> TensorBoard tag (nested dicts, e.g. sim_success per family, become tag/<key>)
TAGS = {"train_loss": "train/loss", "samples_per_s": "train/samples_per_s", "val_loss": "val/loss",
        "sim_success": "sim/success", "sim_spl": "sim/spl"}


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The rows of a metrics.jsonl; a line a crash tore (the last one) is not a row."""
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def summary_writer(log_dir: Path) -> Any:
    """torch's TensorBoard SummaryWriter without TensorFlow: tensorboard's own no-TF switch
    (`tensorboard.compat.notf`) makes it use its stub instead of importing TensorFlow (tens of seconds)."""
    require_extra("tensorboard", "train", "TensorBoard logging (train.tensorboard = true)")
    if "tensorflow" not in sys.modules:
        sys.modules.setdefault("tensorboard.compat.notf", types.ModuleType("tensorboard.compat.notf"))
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(log_dir=str(log_dir))


class MetricsLog:
    """Appends rows to OUT/metrics.jsonl and mirrors them to TensorBoard / W&B / `on_row`."""

    def __init__(self, out: Path, kept: list[dict[str, Any]], *, tensorboard: bool, wandb_project: str,
                 config: dict[str, Any], on_row: Callable[[dict[str, Any]], None] | None = None,
                 say: Callable[[str], None] | None = None):
        self.path, self.rows, self.on_row = out / METRICS_FILE, list(kept), on_row
        atomic_write_bytes(self.path, "".join(json.dumps(r) + "\n" for r in self.rows).encode())  # a resume's rows
        self.writer = summary_writer(out / TENSORBOARD_DIR) if tensorboard else None
        self.wandb = _wandb_run(wandb_project, out, config, say) if wandb_project else None

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        with open(self.path, "a") as fh:
            fh.write(json.dumps(row) + "\n")
        if self.writer is not None:
            for key, value in row.items():
                tag = TAGS.get(key)
                if tag is None:
                    continue
                for sub, v in (value.items() if isinstance(value, dict) else [("", value)]):
                    self.writer.add_scalar(f"{tag}/{sub}" if sub else tag, v, row["step"])
            self.writer.flush()
        if self.wandb is not None:
            self.wandb.log({k: v for k, v in row.items() if k != "step"}, step=row["step"])
        if self.on_row:
            self.on_row(row)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        if self.wandb is not None:
            self.wandb.finish()


def _wandb_run(project: str, out: Path, config: dict[str, Any], say: Callable[[str], None] | None) -> Any:
    """A W&B run, or None (with one line) when the wandb package is not installed: it is never required."""
    try:
        import wandb
    except ImportError:
        if say:
            say(f"wandb_project {project!r}: the wandb package is not installed; not logging to W&B "
                "(pip install wandb)")
        return None
    return wandb.init(project=project, dir=str(out), config=config, name=out.name)
