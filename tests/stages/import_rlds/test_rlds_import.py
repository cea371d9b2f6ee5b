"""RLDS -> store: the public Language-Table schema (fixtures built here with a plain TFDS builder),
generic Open-X mappings, bad input, and store -> LeRobot of imported data."""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from ltdata.config import apply_overrides
from ltdata.errors import LtdataError
from ltdata.executor import LocalExecutor
from ltdata.frames import read_frames
from ltdata.store import Store
from tests.support.pipelines import small_pipeline

tfds = pytest.importorskip("tensorflow_datasets")  # the `rlds` extra; installed in CI
from PIL import Image  # noqa: E402

from ltdata.stages.import_rlds import import_rlds  # noqa: E402

H, W = 36, 64  # the public data is 360x640; tests keep images tiny (the importer reads any declared size)
TEXTS = ["push the red moon to the blue cube.", "slide the green star  left", "move the yellow pentagon up"]


def jpeg(rgb: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def frame(seed: int, h: int = H, w: int = W) -> np.ndarray:
    """A smooth picture (JPEG-friendly) that differs per seed."""
    y, x = np.mgrid[0:h, 0:w]
    channels = [(x * 3 + seed * 17) % 256, (y * 5 + seed * 31) % 256, ((x + y) * 2 + seed) % 256]
    return np.stack(channels, -1).astype(np.uint8)


def instruction_bytes(text: str) -> np.ndarray:
    out = np.zeros(512, np.int32)
    raw = text.encode()
    out[: len(raw)] = np.frombuffer(raw, np.uint8)
    return out


def lt_episode(k: int, n: int, shape=(H, W)) -> dict:
    """One episode in the public Language-Table schema, with known values."""
    rng = np.random.default_rng(k)
    eff = rng.uniform(0.2, 0.5, (n, 2)).astype(np.float32)
    return {
        "episode_id": f"lt-{k}",
        "steps": [{
            "observation": {"rgb": jpeg(frame(10 * k + i, *shape)), "effector_translation": eff[i],
                            "effector_target_translation": eff[i] + 0.01,
                            "instruction": instruction_bytes(TEXTS[k % len(TEXTS)])},
            "action": rng.uniform(-0.1, 0.1, 2).astype(np.float32),
            "reward": float(i == n - 1), "is_first": i == 0, "is_last": i == n - 1, "is_terminal": i == n - 1,
        } for i in range(n)],
    }


class LanguageTableFixture(tfds.core.GeneratorBasedBuilder):
    """The public Language-Table RLDS layout (version 0.0.1), with episodes that tests choose."""

    VERSION = tfds.core.Version("0.0.1")
    EPISODES: list[dict] = []

    def _info(self):
        F = tfds.features
        return self.dataset_info_from_configs(features=F.FeaturesDict({
            "episode_id": F.Text(),
            "steps": F.Dataset({
                "observation": {
                    "rgb": F.Image(shape=(H, W, 3), dtype=np.uint8, encoding_format="jpeg"),
                    "effector_translation": F.Tensor(shape=(2,), dtype=np.float32),
                    "effector_target_translation": F.Tensor(shape=(2,), dtype=np.float32),
                    "instruction": F.Tensor(shape=(512,), dtype=np.int32),
                },
                "action": F.Tensor(shape=(2,), dtype=np.float32),
                "reward": F.Scalar(dtype=np.float32),
                "is_first": np.bool_, "is_last": np.bool_, "is_terminal": np.bool_,
            }),
        }))

    def _split_generators(self, dl_manager):
        return {"train": self._generate_examples()}

    def _generate_examples(self):
        yield from enumerate(self.EPISODES)


def build_language_table(data_dir: Path, episodes: list[dict]) -> Path:
    LanguageTableFixture.EPISODES = episodes
    builder = LanguageTableFixture(data_dir=str(data_dir))
    builder.download_and_prepare()
    return Path(builder.data_dir)


@pytest.fixture(scope="module")
def lt_public(tmp_path_factory) -> tuple[Path, list[dict]]:
    eps = [lt_episode(k, n) for k, n in enumerate((5, 3, 4))]
    return build_language_table(tmp_path_factory.mktemp("lt_public"), eps), eps


def test_import_public_language_table(lt_public, tmp_path):
    ds_dir, eps = lt_public
    report = import_rlds(ds_dir, tmp_path / "store", small_pipeline())
    assert (report.episodes_read, report.episodes, report.rejected_episodes) == (3, 3, 0)
    assert report.steps == 12 and report.segments == 3
    store = Store.open(tmp_path / "store")
    assert sorted(store.episode_ids()) == ["lt-0", "lt-1", "lt-2"]
    segs = {s["episode_id"]: s for s in store.segments().to_pylist()}
    for ep in eps:
        eid, n = ep["episode_id"], len(ep["steps"])
        steps = store.steps(eid)
        eff = np.stack([s["observation"]["effector_translation"] for s in ep["steps"]])
        tgt = np.stack([s["observation"]["effector_target_translation"] for s in ep["steps"]])
        act = np.stack([s["action"] for s in ep["steps"]])
        for col, values in (("effector_translation", eff), ("effector_target_translation", tgt)):
            np.testing.assert_array_equal(np.stack(steps.column(col).to_numpy(zero_copy_only=False)), values)
        np.testing.assert_array_equal(np.stack(steps.column("action").to_numpy(zero_copy_only=False)), act)
        assert steps.column("step").to_pylist() == list(range(n))
        assert steps.column("time_ns").to_pylist() == [i * 200_000_000 for i in range(n)]  # 5 Hz pipeline
        src = store.frame_source(eid, "rgb")
        assert src.kind == "image_records" and (src.width, src.height) == (W, H)
        got = read_frames(src, store.frames(eid, "rgb"), range(n))
        want = np.stack([np.asarray(Image.open(io.BytesIO(s["observation"]["rgb"]))) for s in ep["steps"]])
        np.testing.assert_array_equal(got, want)  # the encoded bytes were copied, not re-encoded
        seg = segs[eid]
        text = bytes(ep["steps"][0]["observation"]["instruction"][ep["steps"][0]["observation"]["instruction"] > 0]
                     .astype(np.uint8)).decode()
        assert (seg["first_step"], seg["last_step"], seg["instruction_raw"]) == (0, n - 1, text)
        assert seg["instruction"] == text.replace(".", "").replace("  ", " ")  # the paper's cleaning rule
        meta = store.episode_meta(eid)
        assert meta["rlds"] == {"reward_sum": 1.0, "is_terminal": True, "reward": [0.0] * (n - 1) + [1.0],
                                "is_terminal_steps": [False] * (n - 1) + [True]}


def test_import_is_idempotent_and_keeps_other_episodes(lt_public, tmp_path):
    ds_dir, _ = lt_public
    first = import_rlds(ds_dir, tmp_path / "store", small_pipeline())
    again = import_rlds(ds_dir, tmp_path / "store", small_pipeline())
    assert again.resumed == 3 and again.summary()["episodes"] == first.episodes
    assert Store.open(tmp_path / "store").segments().num_rows == 3


def test_import_then_publish_lerobot(lt_public, tmp_path):
    from ltdata.stages.publish import publish

    ds_dir, eps = lt_public
    import_rlds(ds_dir, tmp_path / "store", small_pipeline())
    pipe = small_pipeline(**{"publish.codec": "h264", "publish.validation_share": 0.0,
                             "publish.image_width": 32, "publish.image_height": 18})
    rep = publish(tmp_path / "store", tmp_path / "lerobot", pipe, fmt="lerobot")
    assert (rep.episodes, rep.frames) == (3, 12)
    info = json.loads((tmp_path / "lerobot" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 3 and info["fps"] == 5


def test_open_x_mapping(tmp_path):
    """A generic Open-X dataset: string language_instruction, other keys, wider vectors picked by dims."""

    class OpenXFixture(tfds.core.GeneratorBasedBuilder):
        VERSION = tfds.core.Version("1.0.0")

        def _info(self):
            F = tfds.features
            return self.dataset_info_from_configs(features=F.FeaturesDict({
                "steps": F.Dataset({
                    "observation": {"image": F.Image(shape=(H, W, 3), dtype=np.uint8, encoding_format="jpeg"),
                                    "state": F.Tensor(shape=(7,), dtype=np.float32)},
                    "action": F.Tensor(shape=(7,), dtype=np.float32),
                    "language_instruction": F.Text(),
                }),
                "episode_metadata": {"file_path": F.Text()},
            }))

        def _split_generators(self, dl_manager):
            return {"train": self._generate_examples()}

        def _generate_examples(self):
            for k in range(2):
                yield k, {"steps": [{"observation": {"image": jpeg(frame(k + i)),
                                                     "state": np.arange(7, dtype=np.float32) + i},
                                     "action": np.full(7, 0.01 * i, np.float32),
                                     "language_instruction": "pick up the cup" if i < 2 else "put it down"}
                                    for i in range(4)],
                          "episode_metadata": {"file_path": f"/data/ep{k}.h5"}}

    b = OpenXFixture(data_dir=str(tmp_path / "tfds"))
    b.download_and_prepare()
    pipe = apply_overrides(small_pipeline(), {
        "rlds_import.image": "observation/image", "rlds_import.effector": "observation/state",
        "rlds_import.effector_target": "", "rlds_import.instruction": "language_instruction",
        "rlds_import.effector_dims": [2, 3], "rlds_import.action_dims": [0, 1]})
    report = import_rlds(b.data_dir, tmp_path / "store", pipe)
    assert (report.episodes, report.segments) == (2, 4)
    store = Store.open(tmp_path / "store")
    assert store.episode_ids() == ["train-000000", "train-000001"]
    eff = np.stack(store.steps("train-000000").column("effector_translation").to_numpy(zero_copy_only=False))
    np.testing.assert_array_equal(eff, np.array([[2, 3], [3, 4], [4, 5], [5, 6]], np.float64))
    segs = store.segments().to_pylist()
    assert [(s["first_step"], s["last_step"], s["instruction"]) for s in segs[:2]] == [
        (0, 1, "pick up the cup"), (2, 3, "put it down")]


# ---------------------------------------------------------------------------- bad input


def test_not_a_tfds_directory(tmp_path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("hello")
    with pytest.raises(LtdataError, match="not a TFDS dataset directory"):
        import_rlds(tmp_path / "junk", tmp_path / "store", small_pipeline())


def test_missing_feature_names_the_key(lt_public, tmp_path):
    ds_dir, _ = lt_public
    pipe = apply_overrides(small_pipeline(), {"rlds_import.action": "observation/velocity"})
    with pytest.raises(LtdataError,
                       match=r"features.json: no step feature 'observation/velocity'.*rlds_import\]\.action"):
        import_rlds(ds_dir, tmp_path / "store", pipe)
    pipe = apply_overrides(small_pipeline(), {"rlds_import.action_dims": [0, 5]})
    with pytest.raises(LtdataError, match="action_dims"):
        import_rlds(ds_dir, tmp_path / "store", pipe)


def test_bad_episodes_are_rejected_and_counted(tmp_path):
    good = lt_episode(0, 3)
    wrong_size = lt_episode(1, 3)
    wrong_size["steps"][1]["observation"]["rgb"] = jpeg(frame(5, H // 2, W // 2))  # TFDS does not check
    bad_utf8 = lt_episode(2, 3)
    raw = np.zeros(512, np.int32)
    raw[:3] = [0x70, 0xFF, 0xFE]  # not UTF-8
    for s in bad_utf8["steps"]:
        s["observation"]["instruction"] = raw
    dup = lt_episode(0, 3)  # same id (and values) as `good`: whichever TFDS' shuffle puts second is rejected
    nan_reward = lt_episode(3, 3)
    nan_reward["steps"][1]["reward"] = float("nan")  # would be published back as it is
    ds_dir = build_language_table(tmp_path / "tfds", [good, wrong_size, bad_utf8, dup, nan_reward])
    report = import_rlds(ds_dir, tmp_path / "store", small_pipeline())
    assert (report.episodes_read, report.episodes, report.rejected_episodes) == (5, 1, 4)
    by_id = {r.record.split()[1]: r for r in report.rejects}  # record: "<split>[<index>] <episode id> [step i]"
    assert sorted((eid, r.reason) for eid, r in by_id.items()) == [
        ("lt-0", "duplicate_episode"), ("lt-1", "bad_feature"), ("lt-2", "bad_feature"), ("lt-3", "non_finite")]
    assert by_id["lt-3"].record.endswith("step 1") and "reward" in by_id["lt-3"].message
    assert "32x18" in by_id["lt-1"].message and by_id["lt-1"].record.endswith("step 1")
    assert "not UTF-8" in by_id["lt-2"].message
    store = Store.open(tmp_path / "store")
    assert store.episode_ids() == ["lt-0"] and len(store.rejects("ingest-rlds")) == 4
    with pytest.raises(LtdataError, match="--strict"):
        import_rlds(ds_dir, tmp_path / "store2", small_pipeline(), strict=True)
    # --workers 2: one task per episode in worker processes, kept or rejected in read order: the same store
    two = import_rlds(ds_dir, tmp_path / "two", small_pipeline(), executor=LocalExecutor(2))
    assert [r.to_dict() for r in two.rejects] == [r.to_dict() for r in report.rejects]
    assert _digest(tmp_path / "two") == _digest(tmp_path / "store")
    assert not [p for p in (tmp_path / "two" / "episodes").iterdir() if p.name.startswith(".")]  # no temp dir left


def _digest(root: Path) -> dict[str, str]:
    """sha256 of every file of a store but its info and lock (they name the store's own path and owner)."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in ("store.json", ".lock") and not p.name.startswith(".")}


def test_cli_ingest_from_rlds(lt_public, tmp_path):
    from ltdata_cli.main import app
    from typer.testing import CliRunner

    ds_dir, _ = lt_public
    res = CliRunner().invoke(app, ["ingest", "--from", "rlds", str(ds_dir.parent.parent), "--out", str(tmp_path / "s"),
                                   "--json", "--set", "camera.width=320", "--set", "camera.height=180"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert (summary["episodes_read"], summary["episodes"], summary["rejected_episodes"]) == (3, 3, 0)
    res = CliRunner().invoke(app, ["ingest", "--from", "video", str(ds_dir), "--out", str(tmp_path / "s")])
    assert res.exit_code == 2 and "--from" in res.output
