"""One override path: every command's flags and `--set` meet in `apply_overrides`; a flag wins over a `--set`
of the same key only when it is given; every value is checked (type, range, enum) and echoed in the summary.

The config-building half of each command runs for real; the stage it would hand the config to is replaced
by a recorder that stops the command, so each flag/--set pair costs milliseconds.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import pytest
from ltdata_cli.main import app
from typer.testing import CliRunner

from ltdata.config import Override, Pipeline, apply_overrides, gather_overrides, load_pipeline, parse_set_option
from ltdata.errors import UsageError
from ltdata.store import Store, StoreInfo

runner = CliRunner()


class _Stop(Exception):
    """Raised by the recorder in place of the stage: the config has been built."""


def _recorder(seen: dict[str, Any]) -> Callable[..., Any]:
    def record(*args: Any, **kwargs: Any) -> Any:
        seen["config"] = args[2]  # every stage takes (input, output/labels, pipeline or config, ...)
        raise _Stop

    return record


STAGES = {"ingest": "ltdata_cli.ingest.ingest", "publish": "ltdata.stages.publish.publish",
          "relabel-join": "ltdata.stages.relabel_join.relabel_join", "train": "ltdata.policy.train.train",
          "ingest-rlds": "ltdata.stages.import_rlds.import_rlds"}


@pytest.fixture
def build(tmp_path, monkeypatch):
    """build(command, *args) -> the config the command would hand its stage."""
    store = tmp_path / "store"
    Store.create(store, StoreInfo(control_rate_hz=5.0, pipeline=load_pipeline("language_table_real").to_dict()))

    def run(command: str, *args: str) -> Any:
        seen: dict[str, Any] = {}
        monkeypatch.setattr(STAGES[command], _recorder(seen))
        argv = {
            "ingest": ["ingest", str(tmp_path / "raw"), "--out", str(tmp_path / "s")],
            "ingest-rlds": ["ingest", "--from", "rlds", str(tmp_path / "rlds"), "--out", str(tmp_path / "s")],
            "publish": ["publish", str(store), "--out", str(tmp_path / "ds")],
            "relabel-join": ["relabel-join", str(store), str(tmp_path / "labels.csv")],
            "train": ["train", "--dataset", str(tmp_path / "ds"), "--out", str(tmp_path / "run")],
        }[command]
        result = runner.invoke(app, [*argv, *args])
        assert isinstance(result.exception, _Stop), result.output
        return seen["config"]

    return run


# (command, flag arguments, --set item, what to read, value from the flag, value from the --set)
PAIRS = [
    ("ingest", ["--camera-latency", "0.05"], "camera.latency=0.12", lambda p: p.camera.latency, "0.05", "0.12"),
    ("ingest", ["--control-rate", "10"], "sync.control_rate_hz=2", lambda p: p.sync.control_rate_hz, 10.0, 2.0),
    ("ingest", ["--frame-choice", "latest"], "sync.frame_choice=nearest", lambda p: p.sync.frame_choice,
     "latest", "nearest"),
    ("ingest", ["--time-unit", "ms"], "robot_log.time_unit=us", lambda p: p.robot_log.time_unit, "ms", "us"),
    ("ingest", ["--time-unit", "ms"], "camera.time_unit=us", lambda p: p.camera.time_unit, "ms", "us"),
    ("publish", ["--layout", "segments"], "publish.layout=collect", lambda p: p.publish.layout, "segments", "collect"),
    ("publish", ["--codec", "hevc"], "publish.codec=h264", lambda p: p.publish.codec, "hevc", "h264"),
    ("publish", ["--crf", "20"], "publish.crf=40", lambda p: p.publish.crf, 20, 40),
    ("publish", ["--g", "4"], "publish.g=8", lambda p: p.publish.g, 4, 8),
    ("publish", ["--preset", "8"], "publish.preset=10", lambda p: p.publish.preset, "8", "10"),
    ("publish", ["--image-size", "160x90"], "publish.image_width=200", lambda p: p.publish.image_width, 160, 200),
    ("publish", ["--image-size", "160x90"], "publish.image_height=100", lambda p: p.publish.image_height, 90, 100),
    ("publish", ["--validation-share", "0.2"], "publish.validation_share=0", lambda p: p.publish.validation_share,
     0.2, 0.0),
    ("publish", ["--format-variant", "tfrecord"], "rlds.variant=array_record", lambda p: p.rlds.variant,
     "tfrecord", "array_record"),
    ("relabel-join", ["--time-unit", "frame"], "labels.time_unit=s", lambda p: p.labels.time_unit, "frame", "s"),
    ("relabel-join", ["--clip-tolerance", "0.5"], "labels.clip_tolerance_s=2", lambda p: p.labels.clip_tolerance_s,
     0.5, 2.0),
    ("relabel-join", ["--min-steps", "3"], "labels.min_steps=4", lambda p: p.labels.min_steps, 3, 4),
    ("relabel-join", ["--gap-policy", "split"], "labels.gap_policy=reject", lambda p: p.labels.gap_policy, "split",
     "reject"),
    ("relabel-join", ["--no-nfkc"], "labels.nfkc=true", lambda p: p.labels.nfkc, False, True),
    ("relabel-join", ["--no-lowercase"], "labels.lowercase=true", lambda p: p.labels.lowercase, False, True),
    ("train", ["--steps", "7"], "steps=9", lambda c: c.steps, 7, 9),
    ("train", ["--batch-size", "4"], "batch_size=6", lambda c: c.batch_size, 4, 6),
    ("train", ["--image-size", "80x45"], "model.image_width=96", lambda c: c.model.image_width, 80, 96),
    ("train", ["--image-size", "80x45"], "model.image_height=54", lambda c: c.model.image_height, 45, 54),
    ("train", ["--text-encoder", "minilm"], "text_encoder.kind=clip", lambda c: c.text_encoder.kind, "minilm", "clip"),
    ("train", ["--text-encoder", "clip:/m"], "text_encoder.path=/n", lambda c: c.text_encoder.path, "/m", "/n"),
    ("train", ["--workers", "0"], "loader.num_workers=3", lambda c: c.loader.num_workers, 0, 3),
    ("train", ["--device", "cpu"], "device=cuda", lambda c: c.device, "cpu", "cuda"),
    ("train", ["--cache-dir", "/tmp/a"], "loader.cache_dir=/tmp/b", lambda c: c.loader.cache_dir, "/tmp/a", "/tmp/b"),
    ("train", ["--log-every", "3"], "log_every=4", lambda c: c.log_every, 3, 4),
    ("train", ["--val-every", "5"], "val_every=6", lambda c: c.val_every, 5, 6),
    ("train", ["--val-batches", "0"], "val_batches=2", lambda c: c.val_batches, 0, 2),
    ("train", ["--wandb", "proj"], "wandb_project=other", lambda c: c.wandb_project, "proj", "other"),
    ("train", ["--eval-every", "2"], "sim_eval.every=3", lambda c: c.sim_eval.every, 2, 3),
    ("train", ["--eval-families", "block2block"], 'sim_eval.families=["block2absolutelocation"]',
     lambda c: c.sim_eval.families, ["block2block"], ["block2absolutelocation"]),
    ("train", ["--eval-episodes", "2"], "sim_eval.episodes=3", lambda c: c.sim_eval.episodes, 2, 3),
]
IDS = [f"{c}:{f[0]}:{s.split('=')[0]}" for c, f, s, *_ in PAIRS]


@pytest.mark.parametrize("command,flag,item,read,from_flag,from_set", PAIRS, ids=IDS)
def test_set_alone_lands(build, command, flag, item, read, from_flag, from_set):
    assert read(build(command, "--set", item)) == from_set


@pytest.mark.parametrize("command,flag,item,read,from_flag,from_set", PAIRS, ids=IDS)
def test_flag_alone_lands(build, command, flag, item, read, from_flag, from_set):
    assert read(build(command, *flag)) == from_flag


@pytest.mark.parametrize("command,flag,item,read,from_flag,from_set", PAIRS, ids=IDS)
def test_a_given_flag_wins_over_set(build, command, flag, item, read, from_flag, from_set):
    assert read(build(command, "--set", item, *flag)) == from_flag
    assert read(build(command, *flag, "--set", item)) == from_flag  # whatever the order on the line


def test_the_issue_cases(build):
    """The four overrides the issue saw dropped: each lands with the flag left out."""
    assert build("ingest", "--set", "sync.control_rate_hz=2").sync.control_rate_hz == 2.0
    assert build("publish", "--set", "publish.codec=h264").publish.codec == "h264"
    assert build("publish", "--set", "publish.validation_share=0").publish.validation_share == 0.0
    assert build("relabel-join", "--set", "labels.lowercase=true").labels.lowercase is True


INGEST = ["ingest", "RAW", "--out", "S"]
PUBLISH = ["publish", "STORE", "--out", "D", "-p", "language_table_real"]


@pytest.mark.parametrize("argv,needle", [
    ([*INGEST, "--set", "sync.control_rate_hz=fast"], "sync.control_rate_hz (from --set): expected a number"),
    ([*INGEST, "--control-rate", "0"], "sync.control_rate_hz (from --control-rate): 0.0 is out of range"),
    ([*INGEST, "--camera-latency", "80ms"], "write the latency in seconds (e.g. 0.08) or auto"),
    ([*INGEST, "--frame-choice", "middle"], "sync.frame_choice (from --frame-choice): 'middle' is not one of"),
    ([*INGEST, "--set", "sync.bogus=1"], "sync.bogus (from --set): unknown key 'bogus'"),
    ([*INGEST, "--set", "sync"], "expected KEY=VALUE"),
    ([*PUBLISH, "--set", "publish.codec=vp9"], "'vp9' is not one of"),
    ([*PUBLISH, "--validation-share", "1.5"], "must be >= 0 and <= 1"),
    (["train", "--dataset", "D", "--set", "lr=-1"], "lr (from --set): -1.0 is out of range: must be > 0"),
    (["train", "--dataset", "D", "--set", "model.nope=1"], "model.nope (from --set): unknown key 'nope'"),
    (["train", "--dataset", "D", "--batch-size", "0"], "batch_size (from --batch-size): 0 is out of range"),
])
def test_bad_overrides_are_one_clear_line_exit_2(argv, needle):
    result = runner.invoke(app, argv)
    assert result.exit_code == 2, result.output
    assert needle in result.output, result.output
    assert result.output.count("error:") == 1 and "Traceback" not in result.output


def test_relabel_join_refuses_settings_it_would_ignore(build, tmp_path):
    store = tmp_path / "store"
    result = runner.invoke(app, ["relabel-join", str(store), str(tmp_path / "l.csv"), "--set",
                                 "sync.control_rate_hz=2"])
    assert result.exit_code == 2 and "relabel-join reads only labels.* settings" in result.output


def test_dotted_keys_descend_into_dict_fields():
    base = apply_overrides(Pipeline(), {"robot_log.columns": {"time": "t"}})
    pipe = apply_overrides(base, parse_set_option(["robot_log.columns.effector_x=ee_x"]))
    assert pipe.robot_log.columns == {"time": "t", "effector_x": "ee_x"}
    with pytest.raises(UsageError, match="'control_rate_hz' is a value, not a table"):
        apply_overrides(Pipeline(), parse_set_option(["sync.control_rate_hz.x=1"]))
    whole = apply_overrides(Pipeline(), parse_set_option(['sync={control_rate_hz=2}']))  # a TOML inline table
    assert (whole.sync.control_rate_hz, whole.sync.frame_choice) == (2.0, "latest")  # merged, not replaced


def test_the_same_function_serves_any_config_dataclass():
    from ltdata.policy.train import TrainConfig

    cfg = apply_overrides(TrainConfig(), [Override("loader.augment", False), Override("model.dropout", 0.0)])
    assert (cfg.loader.augment, cfg.model.dropout) == (False, 0.0)
    assert TrainConfig().loader.augment is True  # a copy: the input is untouched


def test_gather_keeps_set_values_a_flag_leaves_at_its_default():
    got = gather_overrides(["sync.control_rate_hz=2"], [Override("sync.control_rate_hz", None, "--control-rate"),
                                                          Override("camera.latency", "auto", "--camera-latency")])
    assert [str(o) for o in got] == ["sync.control_rate_hz=2 (--set)", "camera.latency=auto (--camera-latency)"]
    got = gather_overrides(["sync.control_rate_hz=2"], [Override("sync.control_rate_hz", 10, "--control-rate")])
    assert [str(o) for o in got] == ["sync.control_rate_hz=10 (--control-rate, over --set)"]


def test_ingest_run_uses_and_echoes_the_overrides(raw_corpus, tmp_path):
    raw, _ = raw_corpus
    args = ["ingest", str(raw), "--out", str(tmp_path / "s"), "--no-qa", "--set", "camera.width=320",
            "--set", "camera.height=180", "--set", "sync.control_rate_hz=2", "--camera-latency", "0.1"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert Store.open(tmp_path / "s").control_rate_hz == 2.0
    assert ("overrides: camera.width=320 (--set), camera.height=180 (--set), sync.control_rate_hz=2 (--set), "
            "camera.latency=0.1 (--camera-latency)") in result.output
    assert "steps at 2 Hz" in result.output and "{" not in result.output  # no dict reprs
    assert "camera latency: " in result.output and " 100 ms (configured)" in result.output
    summary = json.loads(runner.invoke(app, [*args, "--json"]).stdout)
    assert {"key": "sync.control_rate_hz", "value": 2, "source": "--set"} in summary["overrides"]
    assert {r["latency_ms"] for r in summary["latency"]} == {100.0}
