"""Training feedback without a terminal: log lines, metrics.jsonl at the log cadence, bounded validation,
TensorBoard event files, the optional W&B hook, a final summary that matches metrics.jsonl."""

from __future__ import annotations

import json
import stat
import sys
from pathlib import Path

import pytest
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.policy.metrics import read_metrics
from ltdata.policy.train import Trainer, train

from .test_train_loader import toy_dataset  # noqa: F401  (module fixture)
from .test_train_loop import tiny_config

TINY_TOML = ("batch_size = 8\nlog_every = 2\nval_every = 3\nval_batches = 1\ncheckpoint_every = 1000\n"
             "[model]\nimage_height = 45\nimage_width = 80\nconv_channels = [8, 16, 16, 32]\nd_model = 32\n"
             "ffn_dim = 32\nhead_width = 64\nhead_bottleneck = 32\n[loader]\nnum_workers = 0\naugment = false\n")


def _run_cli(toy_dataset, tmp_path: Path, *extra: str):  # noqa: F811
    conf = tmp_path / "tiny.toml"
    conf.write_text(TINY_TOML)
    return CliRunner().invoke(app, ["train", "--dataset", str(toy_dataset), "--out", str(tmp_path / "run"),
                                    "--config", str(conf), "--steps", "6", *extra])


def test_cli_logs_each_log_step_without_a_terminal_and_sums_up_as_metrics(toy_dataset, tmp_path):  # noqa: F811
    res = _run_cli(toy_dataset, tmp_path)
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    train_lines = [ln for ln in lines if ln.startswith("step ") and " loss " in ln and "samples/s" in ln]
    assert [ln.split()[1] for ln in train_lines] == ["2/6", "4/6", "6/6"], res.output
    assert all(" ETA " in ln for ln in train_lines)
    val_lines = [ln for ln in lines if "validation loss" in ln and ln.startswith("step ")]
    assert [ln.split()[1] for ln in val_lines] == ["3/6", "6/6"], res.output
    rows = read_metrics(tmp_path / "run" / "metrics.jsonl")
    train_rows = [r for r in rows if "train_loss" in r]
    assert [r["step"] for r in train_rows] == [2, 4, 6]
    assert [r["step"] for r in rows if "val_loss" in r] == [3, 6]
    last, last_val = train_rows[-1], [r for r in rows if "val_loss" in r][-1]
    summary = next(ln for ln in lines if ln.startswith("trained "))
    assert f"train loss {last['train_loss']:.4g} " in summary
    assert f"validation loss {last_val['val_loss']:.4g}," in summary
    assert f"{last['samples_per_s']:.1f} samples/s" in summary


def test_cli_json_summary_carries_the_last_logged_numbers(toy_dataset, tmp_path):  # noqa: F811
    res = _run_cli(toy_dataset, tmp_path, "--json", "--no-resume")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    rows = read_metrics(tmp_path / "run" / "metrics.jsonl")
    assert summary["train_loss"] == [r for r in rows if "train_loss" in r][-1]["train_loss"]
    assert summary["val_loss"] == [r for r in rows if "val_loss" in r][-1]["val_loss"]
    assert summary["samples_per_s"] == [r for r in rows if "train_loss" in r][-1]["samples_per_s"]


def test_metrics_rows_are_on_disk_at_the_log_cadence_not_only_at_checkpoints(toy_dataset, tmp_path):  # noqa: F811
    cfg = tiny_config(6)
    cfg.log_every, cfg.checkpoint_every, cfg.tensorboard = 2, 1000, False
    seen: list[tuple[int, list[int]]] = []

    def on_row(row: dict) -> None:  # the file already holds the row when the caller hears of it
        seen.append((row["step"], [r["step"] for r in read_metrics(tmp_path / "run" / "metrics.jsonl")]))

    train(toy_dataset, tmp_path / "run", cfg, on_row=on_row)
    assert seen[:2] == [(2, [2]), (4, [2, 4])]
    assert not (tmp_path / "run" / "tensorboard").exists()


def test_validation_is_a_bounded_sample_unless_the_full_pass_is_asked(toy_dataset, tmp_path):  # noqa: F811
    cfg = tiny_config(1)
    cfg.loader.val_fraction = 0.5  # two validation episodes, about 20 windows
    cfg.batch_size, cfg.val_batches = 4, 1
    trainer = Trainer(toy_dataset, tmp_path / "run", cfg)
    seen = []
    original = trainer.loss

    def counting(batch):
        seen.append(len(batch["action"]))
        return original(batch)

    trainer.loss = counting
    trainer.validate()
    assert seen == [4]  # bounded: one batch of 4 windows
    seen.clear()
    trainer.cfg.val_batches = 0  # the whole split
    trainer.validate()
    assert sum(seen) == sum(e.length for e in trainer.val_stream.episodes) > 4
    from ltdata.policy.train import TrainConfig

    assert 0 < TrainConfig().val_batches <= 100  # the default is bounded


def test_tensorboard_event_files_hold_the_metrics_rows(toy_dataset, tmp_path):  # noqa: F811
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = tiny_config(4)
    cfg.log_every, cfg.val_every, cfg.val_batches = 2, 2, 1
    train(toy_dataset, tmp_path / "run", cfg)
    events = list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))
    assert len(events) == 1
    acc = EventAccumulator(str(events[0]))
    acc.Reload()
    rows = read_metrics(tmp_path / "run" / "metrics.jsonl")
    want = [(r["step"], r["train_loss"]) for r in rows if "train_loss" in r]
    assert [(e.step, pytest.approx(e.value, rel=1e-6)) for e in acc.Scalars("train/loss")] == want
    assert [e.step for e in acc.Scalars("val/loss")] == [2, 4]


def test_wandb_is_skipped_cleanly_when_the_package_is_absent(toy_dataset, tmp_path, monkeypatch):  # noqa: F811
    monkeypatch.setitem(sys.modules, "wandb", None)  # `import wandb` fails as if it were not installed
    cfg = tiny_config(2)
    cfg.log_every, cfg.wandb_project, cfg.tensorboard = 1, "my-project", False
    said: list[str] = []
    result = train(toy_dataset, tmp_path / "run", cfg, say=said.append)
    assert result.steps == 2
    assert len(said) == 1 and "wandb" in said[0] and "not installed" in said[0]
    assert not (tmp_path / "run" / "wandb").exists()


def test_checkpoint_folders_are_readable_by_group_and_others(toy_dataset, tmp_path):  # noqa: F811
    result = train(toy_dataset, tmp_path / "run", tiny_config(1))
    plain = tmp_path / "plain"
    plain.mkdir()  # what the umask gives any other output folder
    for folder in (result.checkpoint, result.checkpoint.parent / "step_000001"):
        assert stat.S_IMODE(folder.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) != 0o700


def test_a_split_smaller_than_one_batch_is_an_error_not_a_silent_hang(toy_dataset, tmp_path):  # noqa: F811
    from ltdata.errors import InputError

    cfg = tiny_config(2)
    cfg.batch_size, cfg.tensorboard = 64, False  # about 30 training samples: drop_last leaves no batch
    with pytest.raises(InputError, match="does not fill one batch of 64"):
        train(toy_dataset, tmp_path / "run", cfg)
