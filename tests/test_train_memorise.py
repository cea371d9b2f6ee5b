"""The memorisation chain at toy size: oracle demonstrations -> dataset -> LAVA whose training loss
falls -> `ltdata eval` of the checkpoint on the same seeds, at the dataset's control rate."""

from __future__ import annotations

import json

import pytest

from ltdata.errors import LtdataError
from ltdata.formats import lerobot as lr
from ltdata.policy.checkpoint import load_policy
from ltdata.policy.train import TrainConfig, train
from ltdata.sim.collect import CollectConfig
from ltdata.sim.demonstrations import oracle_dataset
from ltdata.sim.evaluate import EvalConfig, evaluate
from ltdata.sim.oracle_collect import OracleCollectConfig

SEED = 2


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    cfg = OracleCollectConfig(("block2block",), 2, recorder=CollectConfig(block_set="BLOCK_4", seed=SEED))
    return oracle_dataset(tmp_path_factory.mktemp("memorise"), cfg, latency=0.08,
                          overrides={"publish.validation_share": 0.0})


def _toy(steps: int) -> TrainConfig:
    cfg = TrainConfig(steps=steps, batch_size=8, lr=1e-3, val_every=0, checkpoint_every=steps, log_every=10,
                      tensorboard=False)
    m = cfg.model
    m.image_width, m.image_height, m.conv_channels = 64, 36, [4, 8, 8, 8]
    m.d_model, m.ffn_dim, m.fusion_layers, m.temporal_layers, m.dropout = 32, 32, 1, 1, 0.0
    m.head_width, m.head_bottleneck, m.head_blocks = 64, 16, 1
    cfg.loader.augment, cfg.loader.num_workers, cfg.loader.shuffle_buffer = False, 0, 64
    return cfg


def test_training_loss_falls_and_eval_runs_the_checkpoint_at_the_dataset_rate(dataset, tmp_path):
    fps = lr.read_info(dataset)["fps"]
    run = train(dataset, tmp_path / "run", _toy(80))
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines() if x.strip()]
    losses = [r["train_loss"] for r in rows if r.get("train_loss") is not None]
    # 80 toy steps see the start of the fall (benchmarks/memorise.py follows it to 0.02): the best of the last
    # three logged windows is well under the first
    assert len(losses) == 8 and min(losses[-3:]) < 0.93 * losses[0], losses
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
