"""Training, checkpoints, resume, the Policy protocol, text encoders and the CLI (tiny model, 45x80)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ltdata.errors import LtdataError
from ltdata.policy.checkpoint import load_policy
from ltdata.policy.lava import LavaConfig
from ltdata.policy.loader import LeRobotDatasetInfo
from ltdata.policy.protocol import Policy
from ltdata.policy.text_encoders import TextEncoderSpec, build_text_encoder
from ltdata.policy.toy_dataset import GOALS
from ltdata.policy.train import TrainConfig, Trainer, load_train_config, train

from .test_train_loader import toy_dataset  # noqa: F401  (module fixture)


def tiny_config(steps: int, **kw) -> TrainConfig:
    cfg = TrainConfig(steps=steps, batch_size=16, val_every=0, checkpoint_every=10_000, log_every=5, **kw)
    cfg.model = LavaConfig(image_height=45, image_width=80, conv_channels=[8, 16, 16, 32], d_model=32, ffn_dim=32,
                           head_width=128, head_bottleneck=32)
    cfg.loader.num_workers = 0
    cfg.loader.augment = False
    cfg.loader.shuffle_buffer = 64
    return cfg


def _metrics(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_tiny_overfit_loss_falls_tenfold(toy_dataset, tmp_path):  # noqa: F811
    cfg = tiny_config(150)
    cfg.model.dropout = 0.0
    cfg.loader.val_fraction = 0.25  # 3 training episodes, about 30 samples
    train_eps, _ = LeRobotDatasetInfo(toy_dataset).split(cfg.loader.val_fraction)
    cfg.batch_size = sum(e.length for e in train_eps)  # one full batch per step: a clean overfit
    cfg.loader.cache_dir = str(tmp_path / "frames")  # each step is an epoch: decode once
    result = train(toy_dataset, tmp_path / "run", cfg)
    losses = [r["train_loss"] for r in _metrics(tmp_path / "run") if "train_loss" in r]
    assert losses[0] / losses[-1] >= 10, losses
    assert (tmp_path / "run" / "learning_curve.png").stat().st_size > 1000
    assert result.val_loss is not None and np.isfinite(result.val_loss)


def test_cosine_schedule_warms_up_then_falls_to_zero_and_reaches_the_optimizer(toy_dataset, tmp_path):  # noqa: F811
    from ltdata.policy.train import learning_rate

    cfg = tiny_config(20, lr=2e-3, lr_schedule="cosine", warmup_steps=4)
    rates = [learning_rate(cfg, k) for k in range(20)]
    np.testing.assert_allclose(rates[:4], [5e-4, 1e-3, 1.5e-3, 2e-3])
    assert rates[4] == 2e-3 and all(a > b for a, b in zip(rates[4:], rates[5:])) and rates[-1] < 2e-3 * 0.01
    assert abs(learning_rate(cfg, 4 + 8) - 1e-3) < 1e-12  # half way down the cosine: half the rate
    assert {learning_rate(tiny_config(20), k) for k in range(20)} == {1e-3}  # the default stays the paper's
    trainer = Trainer(toy_dataset, tmp_path / "run", cfg)
    seen = []
    trainer.run(on_step=lambda step, total, loss: seen.append(trainer.optimizer.param_groups[0]["lr"]))
    np.testing.assert_allclose(seen, rates)
    with pytest.raises(LtdataError, match="lr_schedule 'linear'"):
        Trainer(toy_dataset, tmp_path / "bad", tiny_config(5, lr_schedule="linear"))


def test_checkpoint_policy_matches_the_trained_model_and_protocol(toy_dataset, tmp_path):  # noqa: F811
    trainer = Trainer(toy_dataset, tmp_path / "run", tiny_config(3))
    result = trainer.run()
    policy = load_policy(result.checkpoint)
    assert isinstance(policy, Policy)
    assert policy.control_rate_hz == 5.0 and policy.image_size == (45, 80) and policy.observation_keys == ("rgb",)
    rng = np.random.default_rng(0)
    obs = [rng.integers(0, 256, (45, 80, 3), dtype=np.uint8) for _ in range(6)]
    text = "move to the left side"
    policy.reset(text + "!!")  # cleaned like the training text
    assert policy.instruction == text
    got = [policy.act({"rgb": o}) for o in obs]
    assert all(a.shape == (2,) and a.dtype == np.float32 and np.all(np.abs(a) <= 0.1) for a in got)
    # the same computation by hand: 4-frame windows with the first frame repeated, denormalized, clipped
    model = trainer.model.eval()
    lang = trainer.text.encode([text])
    with torch.no_grad():
        for t in (0, 1, 5):
            idx = [max(t - 3 + i, 0) for i in range(4)]
            frames = torch.from_numpy(np.stack([obs[i] for i in idx])).permute(0, 3, 1, 2)[None]
            want = trainer.ds.stats.denormalize(model(frames, lang)[0].numpy())
            np.testing.assert_allclose(got[t], np.clip(want, -0.1, 0.1), atol=1e-5)


def test_instruction_switch_takes_effect_on_the_next_act(toy_dataset, tmp_path):  # noqa: F811
    policy = load_policy(train(toy_dataset, tmp_path / "run", tiny_config(2)).checkpoint)
    frame = {"rgb": np.full((45, 80, 3), 90, np.uint8)}
    names = list(GOALS)
    policy.reset(names[0])
    a0 = [policy.act(frame) for _ in range(3)]
    policy.set_instruction(names[1])
    a1 = policy.act(frame)
    assert np.allclose(a0[1], a0[2]) and not np.allclose(a1, a0[2])
    policy.reset(names[1])  # same frames, same text -> same action as after the switch
    for _ in range(3):
        b = policy.act(frame)
    np.testing.assert_allclose(b, a1, atol=1e-6)
    big = {"rgb": np.full((90, 160, 3), 90, np.uint8)}  # another env size: resized inside
    assert policy.act(big).shape == (2,)


def test_resume_equals_an_uninterrupted_run(toy_dataset, tmp_path):  # noqa: F811
    straight = train(toy_dataset, tmp_path / "a", tiny_config(8))
    first = tiny_config(4)
    train(toy_dataset, tmp_path / "b", first)
    resumed = train(toy_dataset, tmp_path / "b", tiny_config(8), resume=True)
    from safetensors.torch import load_file

    wa = load_file(str(straight.checkpoint / "model.safetensors"))
    wb = load_file(str(resumed.checkpoint / "model.safetensors"))
    assert wa.keys() == wb.keys()
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0)
    later = lambda run: [r for r in _metrics(run) if r["step"] > 4]  # noqa: E731
    assert [r["step"] for r in later(tmp_path / "b")] == [r["step"] for r in later(tmp_path / "a")] == [5, 8, 8]


def test_resume_with_other_settings_is_refused(toy_dataset, tmp_path):  # noqa: F811
    train(toy_dataset, tmp_path / "run", tiny_config(2))
    other = tiny_config(4)
    other.lr = 1e-4
    with pytest.raises(LtdataError, match="another config"):
        train(toy_dataset, tmp_path / "run", other, resume=True)


def test_training_is_deterministic(toy_dataset, tmp_path):  # noqa: F811
    cfg = tiny_config(3)
    cfg.loader.augment = True
    cfg.loader.num_workers = 2
    a = train(toy_dataset, tmp_path / "a", cfg)
    b = train(toy_dataset, tmp_path / "b", cfg)
    assert a.train_loss == b.train_loss
    assert (a.checkpoint / "model.safetensors").read_bytes() == (b.checkpoint / "model.safetensors").read_bytes()


def _tiny_clip(root: Path) -> Path:
    """A random 2-layer CLIP text model + a byte-level tokenizer, saved like a real one."""
    import os

    os.environ.setdefault("USE_TF", "0")
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection, CLIPTokenizer
    from transformers.models.clip.tokenization_clip import bytes_to_unicode

    root.mkdir(parents=True)
    chars = list(bytes_to_unicode().values())
    vocab = {c: i for i, c in enumerate(chars)}
    vocab.update({c + "</w>": len(chars) + i for i, c in enumerate(chars)})
    vocab["<|startoftext|>"], vocab["<|endoftext|>"] = len(vocab), len(vocab) + 1
    (root / "vocab.json").write_text(json.dumps(vocab))
    (root / "merges.txt").write_text("#version: 0.2\n")
    tok = CLIPTokenizer(str(root / "vocab.json"), str(root / "merges.txt"))
    cfg = CLIPTextConfig(vocab_size=len(vocab), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=77, projection_dim=24,
                         bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"],
                         pad_token_id=vocab["<|endoftext|>"])
    CLIPTextModelWithProjection(cfg).save_pretrained(root)
    tok.save_pretrained(root)
    return root


def test_clip_encoder_from_a_local_directory_trains_and_loads(toy_dataset, tmp_path):  # noqa: F811
    clip = _tiny_clip(tmp_path / "clip")
    enc = build_text_encoder(TextEncoderSpec("clip", str(clip)))
    emb = enc.encode(["push the red star", "push the red star", "b"])
    assert emb.shape == (3, 24) and torch.allclose(emb.norm(dim=1), torch.ones(3), atol=1e-5)
    assert torch.equal(emb[0], emb[1]) and len(enc._cache) == 2  # computed once per unique text
    assert not any(p.requires_grad for p in enc.parameters())
    cfg = tiny_config(2)
    cfg.text_encoder = TextEncoderSpec("clip", str(clip))
    policy = load_policy(train(toy_dataset, tmp_path / "run", cfg).checkpoint)
    policy.reset("move to the top")
    assert policy.act({"rgb": np.zeros((45, 80, 3), np.uint8)}).shape == (2,)


def test_minilm_encoder_is_offline_and_384d():
    enc = build_text_encoder(TextEncoderSpec("minilm"))
    emb = enc.encode(["push the red star to the left", "slide the blue cube up"])
    assert emb.shape == (2, 384) and torch.allclose(emb.norm(dim=1), torch.ones(2), atol=1e-4)


def test_missing_clip_checkpoint_says_how_to_provide_one(tmp_path):
    with pytest.raises(LtdataError, match="save_pretrained"):
        build_text_encoder(TextEncoderSpec.parse(f"clip:{tmp_path / 'none'}"))
    with pytest.raises(LtdataError, match="expected learned, minilm or clip:PATH"):
        TextEncoderSpec.parse("bert")


def test_train_config_toml_is_strict(tmp_path):
    good = tmp_path / "ok.toml"
    good.write_text("steps = 7\n[model]\nimage_height = 90\nimage_width = 160\n[loader]\nnum_workers = 1\n")
    cfg = load_train_config(good)
    assert (cfg.steps, cfg.model.image_height, cfg.loader.num_workers, cfg.lr) == (7, 90, 1, 1e-3)
    bad = tmp_path / "bad.toml"
    bad.write_text("[model]\nimage_hieght = 90\n")
    with pytest.raises(LtdataError, match="unknown key"):
        load_train_config(bad)


def test_cli_train_runs_and_reports(toy_dataset, tmp_path):  # noqa: F811
    from ltdata_cli.main import app
    from typer.testing import CliRunner

    conf = tmp_path / "tiny.toml"
    conf.write_text("batch_size = 8\n[model]\nconv_channels = [8, 16, 16, 32]\nd_model = 32\nffn_dim = 32\n"
                    "head_width = 64\nhead_bottleneck = 32\n[loader]\nnum_workers = 0\n")
    res = CliRunner().invoke(app, ["train", "--dataset", str(toy_dataset), "--out", str(tmp_path / "run"),
                                   "--config", str(conf), "--steps", "2", "--image-size", "80x45", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["steps"] == 2 and Path(summary["checkpoint"]).is_dir()
    from ltdata.policy.checkpoint import load_policy

    assert tuple(load_policy(summary["checkpoint"]).image_size) == (45, 80)  # --image-size is WIDTHxHEIGHT
    res = CliRunner().invoke(app, ["train", "--dataset", str(tmp_path), "--out", str(tmp_path / "x")])
    assert res.exit_code == 3 and "not a LeRobot v3.0 dataset" in res.output


def test_periodic_sim_eval_records_success_per_family(toy_dataset, tmp_path):  # noqa: F811
    pytest.importorskip("pybullet")
    cfg = tiny_config(2)
    cfg.sim_eval.every, cfg.sim_eval.episodes, cfg.sim_eval.max_steps = 1, 1, 3
    cfg.sim_eval.families = ["block2block", "block2absolutelocation"]
    cfg.sim_eval.workers = 2  # worker processes share the cores; the trainer keeps its own threads
    threads = torch.get_num_threads()
    train(toy_dataset, tmp_path / "run", cfg)
    assert torch.get_num_threads() == threads
    sim_rows = [r for r in _metrics(tmp_path / "run") if "sim_success" in r]
    assert [r["step"] for r in sim_rows] == [1, 2]
    for r in sim_rows:
        assert set(r["sim_success"]) == set(r["sim_spl"]) == set(cfg.sim_eval.families)
        assert all(0.0 <= v <= 1.0 for v in r["sim_success"].values())
    assert (tmp_path / "run" / "checkpoints" / "step_000001" / "policy.json").is_file()
    assert (tmp_path / "run" / "learning_curve.png").stat().st_size > 1000


def test_periodic_sim_eval_with_an_unknown_family_fails_before_training(toy_dataset, tmp_path):  # noqa: F811
    pytest.importorskip("pybullet")
    cfg = tiny_config(2)
    cfg.sim_eval.every, cfg.sim_eval.families = 1, ["block2nowhere"]
    with pytest.raises(LtdataError, match="unknown task family block2nowhere"):
        Trainer(toy_dataset, tmp_path / "run", cfg)
    assert not (tmp_path / "run").exists()
