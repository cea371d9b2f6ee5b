"""The memorisation chain at toy size: oracle demonstrations -> dataset -> LAVA whose training loss
falls -> `ltdata eval` of the checkpoint on the same seeds, at the dataset's control rate, handed
the camera frames it was trained on."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ltdata.errors import LtdataError
from ltdata.formats import lerobot as lr
from ltdata.policy.checkpoint import load_policy
from ltdata.policy.loader import LeRobotDatasetInfo, decode_episode
from ltdata.policy.train import TrainConfig, train
from ltdata.sim.collect import CollectConfig
from ltdata.sim.demonstrations import oracle_dataset
from ltdata.sim.env import EnvConfig, LanguageTableEnv
from ltdata.sim.evaluate import EvalConfig, evaluate
from ltdata.sim.oracle_collect import OracleCollectConfig

SEED = 2


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    cfg = OracleCollectConfig(("block2block",), 2, recorder=CollectConfig(block_set="BLOCK_4", seed=SEED))
    return oracle_dataset(tmp_path_factory.mktemp("memorise"), cfg, latency=0.08,
                          overrides={"publish.validation_share": 0.0})


def _toy(steps: int, batch_size: int = 8, lr: float = 1e-3) -> TrainConfig:
    cfg = TrainConfig(steps=steps, batch_size=batch_size, lr=lr, val_every=0, checkpoint_every=steps, log_every=10,
                      tensorboard=False)
    m = cfg.model
    m.image_width, m.image_height, m.conv_channels = 64, 36, [4, 8, 8, 8]
    m.d_model, m.ffn_dim, m.fusion_layers, m.temporal_layers, m.dropout = 32, 32, 1, 1, 0.0
    m.head_width, m.head_bottleneck, m.head_blocks = 64, 16, 1
    cfg.loader.augment, cfg.loader.num_workers, cfg.loader.shuffle_buffer = False, 0, 64
    return cfg


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    """The toy LAVA fitted to the one training episode (the other is the fallback validation split), one
    full batch per step. Its loss first sits on a plateau (~1.30: the same action for every frame) and
    falls once the model reads the frames (measured at lr 5e-3: 1.35, the fall from step ~65, 0.21 at
    step 100, 0.18 at 120; at 1e-3 it leaves the plateau only at ~90 steps, and the 80 steps of batch 8
    this test used to run ended on it: 1.36 -> 1.23)."""
    train_eps, _ = LeRobotDatasetInfo(dataset).split(0.05)
    out = tmp_path_factory.mktemp("run")
    cfg = _toy(120, batch_size=sum(e.length for e in train_eps), lr=5e-3)
    cfg.loader.cache_dir = str(out / "frames")  # each step is an epoch: decode once
    return train(dataset, out / "run", cfg)


def test_training_loss_falls_and_eval_runs_the_checkpoint_at_the_dataset_rate(dataset, trained):
    fps = lr.read_info(dataset)["fps"]
    run = trained
    rows = [json.loads(x) for x in (run.out / "metrics.jsonl").read_text().splitlines() if x.strip()]
    losses = [r["train_loss"] for r in rows if r.get("train_loss") is not None]
    # one episode, one instruction: only the frames can take the loss off the plateau; a model that does
    # not read them (or reads frames that do not match the actions) stays at ~1.3
    assert len(losses) == 12 and min(losses[-2:]) < 0.3 * losses[0], losses
    policy = load_policy(run.checkpoint)
    assert policy.control_rate_hz == fps == 10
    rep = evaluate(EvalConfig(policy=str(run.checkpoint), families=("block2block",), episodes=2, max_steps=3,
                              seed=SEED, block_set="BLOCK_4", control_rate_hz=fps))
    sim = [json.loads(r["source_sim"]) for r in lr.read_sidecar(dataset).to_pylist()]
    # the evaluator poses the training episodes: same seeds, same instructions
    assert [e.seed for e in rep.episodes] == [s["seed"] for s in sorted(sim, key=lambda s: s["index"])]
    assert [e.instruction for e in rep.episodes] == [s["instruction"] for s in sorted(sim, key=lambda s: s["index"])]
    with pytest.raises(LtdataError, match="10 Hz but the environment steps at 5 Hz"):
        evaluate(EvalConfig(policy=str(run.checkpoint), families=("block2block",), episodes=1, max_steps=2,
                            seed=SEED, block_set="BLOCK_4", control_rate_hz=5.0))


def test_the_evaluator_hands_the_policy_the_frames_it_was_trained_on(dataset, trained):
    # The policy asks for the dataset's camera frames (320x180) and resizes them as the loader resized the
    # training frames; a frame rendered natively at the model's 64x36 differs from them by ~10 grey levels
    # on average (aliasing; measured), which took closed-loop memorisation from 60 % to 20 %.
    policy = load_policy(trained.checkpoint)
    ds = LeRobotDatasetInfo(dataset)
    assert tuple(policy.image_size) == ds.video_size == (180, 320)
    assert tuple(policy.input_size) == (36, 64)
    sim = [json.loads(r["source_sim"]) for r in lr.read_sidecar(dataset).to_pylist()]  # one row per episode
    env = LanguageTableEnv(EnvConfig("BLOCK_4", 10.0, None, "none", mode="parity"))
    env.rgb_observations = True
    try:
        for ep in ds.episodes:
            obs, _ = env.reset(seed=sim[ep.index]["seed"], options={"family": "block2block"})
            # what ltdata.sim.evaluate hands a policy: the observation when it asks for the native size,
            # else a render at its size
            view = env.render_rgb(tuple(policy.image_size))
            np.testing.assert_array_equal(view, obs["rgb"])
            live = policy.model_input(view).permute(1, 2, 0).numpy().astype(float)
            recorded = decode_episode(ds, ep, *policy.input_size)[0].astype(float)
            assert np.abs(live - recorded).mean() < 5.0  # video compression only (measured ~3)
    finally:
        env.close()
