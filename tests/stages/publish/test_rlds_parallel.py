"""`publish --format rlds` in parallel: the workers serialize episodes (the parent only copies bytes
into shards), the output does not depend on --workers, `[rlds] jpeg_quality` reaches the encoder,
and one episode the format cannot hold is rejected alone."""

from __future__ import annotations

import io
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ltdata.errors import LtdataError
from ltdata.executor import LocalExecutor
from ltdata.schema import Reason
from ltdata.store import Store
from tests.support.pipelines import small_pipeline

tfds = pytest.importorskip("tensorflow_datasets")  # the `rlds` extra; installed in CI
from PIL import Image  # noqa: E402

from ltdata.formats import rlds  # noqa: E402
from ltdata.stages.publish import publish  # noqa: E402
from tests.stages.import_rlds.test_rlds_import import H, W, frame  # noqa: E402

from .test_rlds_publish import lt_store  # noqa: E402,F401  (the store fixture: 3 imported Language-Table episodes)

SKIP_IMAGES = {"steps": {"observation": {"rgb": tfds.decode.SkipDecoding()}}}


def _pipeline(**kw):
    base = {"publish.validation_share": 0.0, "publish.image_width": W, "publish.image_height": H, "rlds.name": "lt_par"}
    base.update(kw)
    return small_pipeline(**base)


def _shards(data_dir: Path) -> dict[str, bytes]:
    ds_dir = data_dir / "lt_par" / "1.0.0"
    return {p.name: p.read_bytes() for p in sorted(ds_dir.iterdir()) if "-of-" in p.name or p.name == "features.json"}


def _jpegs(data_dir: Path) -> list[bytes]:
    builder = tfds.builder("lt_par", data_dir=str(data_dir))
    episodes = tfds.as_numpy(builder.as_dataset(split="train", decoders=SKIP_IMAGES, shuffle_files=False))
    return [step["observation"]["rgb"] for ep in episodes for step in ep["steps"]]


def _tables(data: bytes) -> dict:
    return Image.open(io.BytesIO(data)).quantization


def test_workers_serialize_and_output_does_not_depend_on_them(lt_store, tmp_path, monkeypatch):  # noqa: F811
    one = publish(lt_store, tmp_path / "j1", _pipeline(), fmt="rlds", executor=LocalExecutor(1))

    def parent_must_not_serialize(self, ep, where=""):
        raise AssertionError("the publish parent serialized an episode; the workers should")

    # spawned workers import their own (unpatched) module: only the parent is forbidden to serialize
    monkeypatch.setattr(rlds.EpisodeEncoder, "encode", parent_must_not_serialize)
    two = publish(lt_store, tmp_path / "j2", _pipeline(), fmt="rlds", executor=LocalExecutor(2))
    assert (one.episodes, one.frames) == (two.episodes, two.frames) == (3, 12)
    assert _shards(tmp_path / "j1") == _shards(tmp_path / "j2")
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no work folders left behind


def test_jpeg_quality_reaches_the_encoder(lt_store, tmp_path):  # noqa: F811
    publish(lt_store, tmp_path / "q95", _pipeline(), fmt="rlds")
    publish(lt_store, tmp_path / "q40", _pipeline(**{"rlds.jpeg_quality": 40}), fmt="rlds", executor=LocalExecutor(2))
    want40, want95 = (_tables(rlds.encode_jpeg(frame(0), q)) for q in (40, 95))
    assert want40 != want95
    for data_dir, want in ((tmp_path / "q95", want95), (tmp_path / "q40", want40)):
        images = _jpegs(data_dir)
        assert len(images) == 12 and all(_tables(img) == want for img in images)
    fps = [tfds.builder("lt_par", data_dir=str(tmp_path / d)).info.metadata["ltdata"]["ltdata_fingerprint"]
           for d in ("q95", "q40")]
    assert fps[0] != fps[1]  # the setting is part of the dataset's fingerprint (and of the resumable pieces')


@pytest.mark.parametrize("quality", [0, 101])
def test_bad_jpeg_quality_is_a_clear_error(lt_store, tmp_path, quality):  # noqa: F811
    with pytest.raises(LtdataError, match=r"rlds\W{1,2}jpeg_quality"):  # the pipeline's range check, or the writer's
        publish(lt_store, tmp_path / "bad", _pipeline(**{"rlds.jpeg_quality": quality}), fmt="rlds")
    assert not (tmp_path / "bad").exists()
    with pytest.raises(LtdataError, match="1..100"):
        rlds.RldsSpec("x", "1.0.0", W, H, ("rgb",), 5.0, jpeg_quality=quality)


def test_an_episode_the_format_cannot_hold_is_rejected_alone(lt_store, tmp_path):  # noqa: F811
    store_dir = tmp_path / "store"
    shutil.copytree(lt_store, store_dir)
    segs = pq.read_table(store_dir / "segments.parquet")
    extra = segs.slice(0, 1).to_pylist()[0]
    long_text = "push the block " + "very " * 120 + "far left"  # > 512 UTF-8 bytes: more than observation/instruction
    long_id = extra["segment_id"] + "-long"
    extra.update(segment_id=long_id, instruction=long_text, instruction_raw=long_text)
    pq.write_table(pa.concat_tables([segs, pa.Table.from_pylist([extra], schema=segs.schema)]),
                   store_dir / "segments.parquet")

    rep = publish(store_dir, tmp_path / "out", _pipeline(), fmt="rlds", executor=LocalExecutor(2))
    assert (rep.episodes, rep.frames) == (3, 12)  # the long one's source still publishes its other segment
    assert [(r.record, r.reason) for r in rep.rejects] == [(long_id, Reason.BAD_FEATURE.value)]
    assert "512" in rep.rejects[0].message
    assert len(Store.open(store_dir).rejects("publish")) == 1


def test_a_publish_that_dies_while_writing_resumes_from_the_worker_pieces(lt_store, tmp_path, monkeypatch):  # noqa: F811
    clean = publish(lt_store, tmp_path / "clean", _pipeline(), fmt="rlds")
    real_write = rlds.RldsFormat.write

    def dies(self, root, job, episodes, info, append_from):
        for _ in episodes:  # every store episode's piece is made, then the parent dies
            pass
        raise KeyboardInterrupt("killed while writing shards")

    monkeypatch.setattr(rlds.RldsFormat, "write", dies)
    with pytest.raises(KeyboardInterrupt):
        publish(lt_store, tmp_path / "out", _pipeline(), fmt="rlds")
    assert not (tmp_path / "out").exists() and list((tmp_path / ".out.partial").glob("pieces/*/result.json"))
    monkeypatch.setattr(rlds.RldsFormat, "write", real_write)
    again = publish(lt_store, tmp_path / "out", _pipeline(), fmt="rlds")
    assert again.resumed_sources == 3 and (again.episodes, again.frames) == (clean.episodes, clean.frames)
    assert _shards(tmp_path / "out") == _shards(tmp_path / "clean")
