"""ltdata's RLDS writer: TFDS loads what it writes (both loaders, both variants), every value
compared; shards independent of --workers; publish-stage integration; store -> RLDS -> store."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest

from ltdata.errors import LtdataError, RejectError
from ltdata.store import Store
from tests.support.pipelines import small_pipeline

tfds = pytest.importorskip("tensorflow_datasets")  # the `rlds` extra; installed in CI
from PIL import Image  # noqa: E402

from ltdata.formats import rlds  # noqa: E402
from ltdata.stages.import_rlds import import_rlds  # noqa: E402
from tests.stages.import_rlds.test_rlds_import import H, W, build_language_table, frame, lt_episode  # noqa: E402

N_EPISODES = 5
IN_ORDER = tfds.ReadConfig(interleave_cycle_length=1)  # shard after shard: episodes in written order


def _episode(i: int) -> rlds.RldsEpisode:
    """Deterministic episode i (top-level so spawned workers can build it)."""
    rng = np.random.default_rng(i)
    n = 2 + i
    vectors = {"effector_translation": rng.normal(size=(n, 2)), "effector_target_translation": rng.normal(size=(n, 2)),
               "action": rng.normal(size=(n, 2))}
    texts = [f"push block {i} left"] * (n - 1) + ["ünïcode ok"]
    return rlds.RldsEpisode("train" if i % 3 else "validation",
                            {"rgb": np.stack([frame(10 * i + k) for k in range(n)])},
                            vectors, texts, completed=i % 2 == 0,
                            metadata={"episode_id": f"ep{i}", "source_episode_id": f"src{i}", "run": i, "first_step": 3,
                                      "last_step": 3 + n - 1, "annotator": "ann", "latency_s": 0.08})


SPEC = rlds.RldsSpec("tiny_rlds", "1.2.0", W, H, ("rgb",), 5.0, shard_bytes=6000)


def _files(ds_dir: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(ds_dir.iterdir()) if "-of-" in p.name or p.name == "features.json"}


def _check_episode(ep: dict, want: rlds.RldsEpisode) -> None:
    """Every value of one loaded episode (numpy, images decoded) against what was written."""
    steps = ep["steps"]
    n = want.n_steps
    assert len(steps["action"]) == n
    for f in ("effector_translation", "effector_target_translation"):
        np.testing.assert_array_equal(steps["observation"][f], want.vectors[f].astype(np.float32))
    np.testing.assert_array_equal(steps["action"], want.vectors["action"].astype(np.float32))
    frames = want.images["rgb"]
    assert steps["observation"]["rgb"].shape == (n, H, W, 3)
    assert np.abs(steps["observation"]["rgb"].astype(int) - frames.astype(int)).mean() < 6  # JPEG (q95, 4:2:0)
    for k in range(n):
        codes = steps["observation"]["instruction"][k]
        text = bytes(codes[codes > 0].astype(np.uint8))
        assert text.decode() == want.instructions[k]
        lang = steps["language_instruction"][k]
        assert (lang.decode() if isinstance(lang, bytes) else lang) == want.instructions[k]
    flags = rlds.step_flags(n, want.completed)
    for k, v in flags.items():
        np.testing.assert_array_equal(np.asarray(steps[k]), v)
    meta = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in ep["episode_metadata"].items()}
    for k, v in want.metadata.items():
        assert meta[k] == pytest.approx(v), k


def _batched(ds) -> list[dict]:
    """tf.data episodes with their steps batched into arrays."""
    out = []
    for ep in ds:
        n = int(ep["steps"].cardinality()) if int(ep["steps"].cardinality()) > 0 else 10_000
        steps = next(iter(tfds.as_numpy(ep["steps"].batch(n))))
        out.append({"steps": steps, "episode_metadata": tfds.as_numpy(ep["episode_metadata"]),
                    "episode_id": tfds.as_numpy(ep["episode_id"])})
    return out


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> dict[int, Path]:
    root = tmp_path_factory.mktemp("rlds_written")
    out = {}
    for workers in (1, 2):
        summary = rlds.write_dataset(root / f"w{workers}", SPEC, range(N_EPISODES), _episode, workers=workers)
        assert (summary.episodes, summary.steps) == (N_EPISODES, sum(2 + i for i in range(N_EPISODES)))
        out[workers] = root / f"w{workers}"
    return out


def test_shards_do_not_depend_on_workers(written):
    one, two = (_files(written[w] / "tiny_rlds" / "1.2.0") for w in (1, 2))
    assert one == two
    assert sum("-train." in k for k in one) > 1  # the shard size rolled over


def test_tfds_loads_every_value(written):
    want = [_episode(i) for i in range(N_EPISODES)]
    by_split = {s: [e for e in want if e.split == s] for s in ("train", "validation")}
    ds_dir = written[2] / "tiny_rlds" / "1.2.0"
    b1 = tfds.builder_from_directory(str(ds_dir))
    b2 = tfds.builder("tiny_rlds", data_dir=str(written[2]))
    for builder in (b1, b2):
        assert builder.info.metadata["control_rate_hz"] == 5.0
        assert {s: builder.info.splits[s].num_examples for s in builder.info.splits} == {"train": 3, "validation": 2}
        for split, eps in by_split.items():
            got = _batched(builder.as_dataset(split=split, shuffle_files=False, read_config=IN_ORDER))
            assert len(got) == len(eps)
            for g, w in zip(got, eps):  # written in input order
                _check_episode(g, w)
    skip = {"steps": {"observation": {"rgb": tfds.decode.SkipDecoding()}}}
    raw = b1.as_dataset(split="train", shuffle_files=False, decoders=skip, read_config=IN_ORDER)
    for ep, w in zip(_batched(raw), by_split["train"]):
        assert list(ep["steps"]["observation"]["rgb"]) == [rlds.encode_jpeg(f) for f in w.images["rgb"]]  # exact JPEGs


def test_array_record_variant_reads_without_tf_data(tmp_path):
    spec = rlds.RldsSpec("tiny_ar", "1.0.0", W, H, ("rgb",), 10.0, variant="array_record")
    rlds.write_dataset(tmp_path, spec, range(3), _episode)
    ds_dir = tmp_path / "tiny_ar" / "1.0.0"
    assert any(p.name.endswith("-of-00001") and "array_record" in p.name for p in ds_dir.iterdir())
    source = tfds.data_source("tiny_ar", data_dir=str(tmp_path), split="train")
    want = [e for e in (_episode(i) for i in range(3)) if e.split == "train"]
    assert len(source) == len(want)
    for k, w in enumerate(want):
        ep = source[k]
        steps = ep["steps"]
        if not isinstance(steps, dict):  # a sequence of step dicts
            steps = {"observation": {key: np.stack([s["observation"][key] for s in steps])
                                     for key in steps[0]["observation"]},
                     **{key: np.stack([s[key] for s in steps]) for key in steps[0] if key != "observation"}}
        _check_episode({"steps": steps, "episode_metadata": ep["episode_metadata"]}, w)


def test_writer_rejects_bad_values():
    enc = rlds.EpisodeEncoder(SPEC)
    ep = _episode(1)
    ep.images["rgb"] = ep.images["rgb"][:, :10]
    with pytest.raises(RejectError, match="expected"):
        enc.encode(ep, "ep1")
    ep = _episode(1)
    small = io.BytesIO()
    Image.fromarray(frame(0, 10, 10)).save(small, format="JPEG")
    ep.images["rgb"] = [small.getvalue()] * ep.n_steps
    with pytest.raises(RejectError, match="10x10"):
        enc.encode(ep, "ep1")
    with pytest.raises(RejectError, match="512"):
        rlds.instruction_array("x" * 513)
    with pytest.raises(RejectError, match="not UTF-8"):
        rlds.instruction_text(np.array([0xC3, 0x28, 0, 0]), "here")
    with pytest.raises(RejectError, match="zero padded"):
        rlds.instruction_text(np.array([0x61, 0, 0x62, 0]), "here")
    assert rlds.instruction_text(rlds.instruction_array("déjà vu"), "") == "déjà vu"


def test_step_conventions():
    f = rlds.step_flags(3, completed=True)  # a hindsight segment: completed, but cut from play (not terminal)
    assert f["is_first"].tolist() == [True, False, False] and f["is_last"].tolist() == [False, False, True]
    assert f["is_terminal"].tolist() == [False, False, False] and f["reward"].tolist() == [0, 0, 1]
    f = rlds.step_flags(2, completed=False)  # a collect run is truncated, not finished
    assert f["is_terminal"].tolist() == [False, False] and f["reward"].tolist() == [0, 0]
    assert f["discount"].tolist() == [1, 1]
    f = rlds.step_flags(3, True, reward=np.array([0, 0.5, 0]), is_terminal=np.array([0, 0, 1]))  # as imported
    assert f["reward"].tolist() == [0, 0.5, 0] and f["is_terminal"].tolist() == [False, False, True]


# ---------------------------------------------------------------------------- the publish stage


@pytest.fixture(scope="module")
def lt_store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("rlds_pub")
    ds_dir = build_language_table(root / "tfds", [lt_episode(k, n) for k, n in enumerate((4, 3, 5))])
    import_rlds(ds_dir, root / "store", small_pipeline())
    return root / "store"


def _pub_pipeline(**kw):
    base = {"publish.validation_share": 0.0, "publish.image_width": W, "publish.image_height": H, "rlds.name": "lt_pub"}
    base.update(kw)
    return small_pipeline(**base)


def test_publish_segments_then_import_round_trip(lt_store, tmp_path):
    from ltdata.stages.publish import publish

    rep = publish(lt_store, tmp_path / "rlds", _pub_pipeline(), fmt="rlds")
    assert (rep.episodes, rep.frames, rep.tasks) == (3, 12, 3)
    store = Store.open(lt_store)
    segs = {s["segment_id"]: s for s in store.segments().to_pylist()}
    builder = tfds.builder("lt_pub", data_dir=str(tmp_path / "rlds"))
    assert builder.info.metadata["control_rate_hz"] == 5.0
    assert builder.info.metadata["ltdata"]["layout"] == "segments"
    got = _batched(builder.as_dataset(split="train", shuffle_files=False, read_config=IN_ORDER))
    assert len(got) == 3
    for ep in got:
        meta = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in ep["episode_metadata"].items()}
        seg = segs[meta["episode_id"]]
        assert (meta["source_episode_id"], meta["first_step"], meta["last_step"]) == (
            seg["episode_id"], seg["first_step"], seg["last_step"])
        assert meta["annotator"] == "rlds" and meta["instruction_raw"] == seg["instruction_raw"]
        steps = store.steps(seg["episode_id"])
        np.testing.assert_array_equal(ep["steps"]["action"],
                                      np.stack(steps.column("action").to_numpy(zero_copy_only=False)).astype(np.float32))
        assert {s.decode() for s in ep["steps"]["language_instruction"]} == {seg["instruction"]}
        # imported from a Language-Table fixture whose last steps are terminal with reward 1: kept as imported
        assert ep["steps"]["is_terminal"].tolist() == [False] * (len(steps) - 1) + [True]
        assert ep["steps"]["reward"].tolist() == [0.0] * (len(steps) - 1) + [1.0]
        assert ep["episode_id"].decode() == meta["episode_id"]  # top-level, as Language-Table has it

    # store -> RLDS -> store: same steps and instructions, images within JPEG tolerance
    back = import_rlds(tmp_path / "rlds", tmp_path / "store2", small_pipeline())
    assert (back.episodes_read, back.episodes, back.segments) == (3, 3, 3)
    store2 = Store.open(tmp_path / "store2")
    seg2 = {s["instruction"]: s for s in store2.segments().to_pylist()}
    for seg in segs.values():
        s2 = seg2[seg["instruction"]]
        a, b = store.steps(seg["episode_id"]), store2.steps(s2["episode_id"])
        for col in ("effector_translation", "effector_target_translation", "action"):
            np.testing.assert_array_equal(np.stack(b.column(col).to_numpy(zero_copy_only=False)),
                                          np.stack(a.column(col).to_numpy(zero_copy_only=False)).astype(np.float32))
        from ltdata.frames import read_frames

        n = seg["n_steps"]
        fa = read_frames(store.frame_source(seg["episode_id"], "rgb"), store.frames(seg["episode_id"], "rgb"), range(n))
        fb = read_frames(store2.frame_source(s2["episode_id"], "rgb"), store2.frames(s2["episode_id"], "rgb"), range(n))
        assert np.abs(fa.astype(int) - fb.astype(int)).mean() < 6  # one JPEG re-encode (q95)


def test_publish_collect_layout_array_record_cli(lt_store, tmp_path):
    from ltdata_cli.main import app
    from typer.testing import CliRunner

    res = CliRunner().invoke(app, ["publish", str(lt_store), "--out", str(tmp_path / "ar"), "--format", "rlds",
                                   "--format-variant", "array_record", "--layout", "collect", "--json", "--image-size",
                                   f"{W}x{H}", "--validation-share", "0", "--set", "rlds.name=lt_collect", "-j", "2"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["frames"] == 12
    source = tfds.data_source("lt_collect", data_dir=str(tmp_path / "ar"), split="train")
    assert len(source) == 3
    ep = source[0]
    steps = ep["steps"]
    flags = [s["is_terminal"] for s in steps] if not isinstance(steps, dict) else list(steps["is_terminal"])
    assert [bool(f) for f in flags] == [False] * (len(flags) - 1) + [True]  # the imported flags, kept
    langs = ([s["language_instruction"] for s in steps] if not isinstance(steps, dict)
             else list(steps["language_instruction"]))
    # one labeled segment covers the run
    assert len({bytes(x) if not isinstance(x, str) else x.encode() for x in langs}) == 1
    res = CliRunner().invoke(app, ["publish", str(lt_store), "--out", str(tmp_path / "ar"), "--format", "rlds",
                                   "--append"])
    assert res.exit_code == 2 and "--append is not supported" in res.output


def test_not_a_dataset_errors(tmp_path):
    with pytest.raises(LtdataError, match="not a TFDS dataset"):
        rlds.open_builder(tmp_path)
    (tmp_path / "x" / "1.0.0").mkdir(parents=True)
    (tmp_path / "x" / "1.0.0" / "dataset_info.json").write_text("{}")
    with pytest.raises(LtdataError, match="features.json"):
        rlds.open_builder(tmp_path)


def _flags_by_id(data_dir: Path, name: str) -> dict[str, dict]:
    """Top-level episode_id -> (split, is_terminal, reward, metadata split) of every episode of every split."""
    builder = tfds.builder(name, data_dir=str(data_dir))
    out = {}
    for split in builder.info.splits:
        for ep in _batched(builder.as_dataset(split=split, shuffle_files=False, read_config=IN_ORDER)):
            out[ep["episode_id"].decode()] = {
                "split": split, "meta_split": ep["episode_metadata"]["split"].decode(),
                "is_terminal": ep["steps"]["is_terminal"].tolist(), "reward": ep["steps"]["reward"].tolist()}
    return out


def test_import_then_publish_keeps_imported_flags_ids_and_uses_val(tmp_path):
    """Non-terminal imported episodes stay non-terminal with their rewards; episode_id is top-level; the
    validation split is named `val` (Open-X), and an import asking for the old `validation` name reads it."""
    from ltdata.stages.publish import publish

    eps = [lt_episode(k, n) for k, n in enumerate((4, 3, 5))]
    for ep in eps[:2]:  # play, truncated: no terminal step, no reward
        for s in ep["steps"]:
            s["is_terminal"], s["reward"] = False, 0.0
    eps[2]["steps"][1]["reward"] = 0.5  # a reward before the end
    want = {ep["episode_id"]: ([s["is_terminal"] for s in ep["steps"]], [s["reward"] for s in ep["steps"]])
            for ep in eps}
    ds_dir = build_language_table(tmp_path / "tfds", eps)
    import_rlds(ds_dir, tmp_path / "store", small_pipeline())
    pipe = _pub_pipeline(**{"publish.validation_share": 0.2, "rlds.name": "lt_flags"})  # lt-0 alone below 0.2
    publish(tmp_path / "store", tmp_path / "out", pipe, fmt="rlds")
    got = _flags_by_id(tmp_path / "out", "lt_flags")
    segs = {s["segment_id"]: s["episode_id"] for s in Store.open(tmp_path / "store").segments().to_pylist()}
    assert sorted(segs) == sorted(got)
    for key, g in got.items():
        assert (g["is_terminal"], g["reward"]) == want[segs[key]], key
        assert g["split"] == g["meta_split"] == ("val" if segs[key] == "lt-0" else "train")

    # the published dataset imported back (naming the old split name) and published again: still the same
    back = import_rlds(tmp_path / "out", tmp_path / "store2",
                       small_pipeline(**{"rlds_import.splits": ["train", "validation"]}))
    assert back.episodes == 3
    publish(tmp_path / "store2", tmp_path / "out2", _pub_pipeline(**{"rlds.name": "lt_flags"}), fmt="rlds")
    again = _flags_by_id(tmp_path / "out2", "lt_flags")
    assert sorted((g["is_terminal"], g["reward"]) for g in again.values()) == sorted(want.values())
