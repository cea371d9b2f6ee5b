"""Splits: a warning when the realised validation share is far from the asked one (the split goes by
collect episode), and `merge` keeping each input's splits."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from ltdata.formats import lerobot as lerobot_fmt
from ltdata.formats.lerobot.layout import split_indices
from ltdata.stages.publish import publish, split_of, split_warnings
from tests.support.pipelines import small_pipeline

from .test_publish_lerobot_interop import store  # noqa: F401  (module fixture)

SHARE = 0.1  # of the corpus' three collect episodes, ep0002 (blake2b fraction 0.043) alone falls below it


def _pipe(**kw):
    return small_pipeline(**{"publish.codec": "h264", "publish.image_width": 64, "publish.image_height": 36, **kw})


def _app():
    from ltdata_cli.main import app

    return app


def test_split_warnings_rule():
    (only,) = split_warnings({"train": 15, "validation": 21}, 0.1)  # the 2-episode store of the report
    assert "21 of 36 episodes (58%)" in only and "validation_share is 0.1" in only
    assert split_warnings({"train": 33, "validation": 3}, 0.1) == []  # 8 % for 10 %: close enough
    assert split_warnings({"train": 36}, 0.05) == [] and split_warnings({}, 0.5) == []
    assert split_warnings({"train": 36}, 0.2) != []  # nothing in validation although a fifth was asked
    assert split_warnings({"train": 15, "val": 21}, 0.1) == split_warnings({"train": 15, "validation": 21}, 0.1)  # RLDS


def test_publish_warns_in_the_report_and_the_cli_summary(store, tmp_path):  # noqa: F811
    assert [e for e in store.episode_ids() if split_of(e, SHARE) == "validation"] == ["ep0002"]
    rep = publish(store.root, tmp_path / "ds", _pipe(**{"publish.validation_share": SHARE}))
    val, total = rep.splits["validation"], rep.episodes
    assert val / total > SHARE + 0.1
    assert rep.warnings == [w for w in rep.warnings if f"{val} of {total} episodes" in w] != []
    res = CliRunner().invoke(_app(), ["publish", str(store.root), "--out", str(tmp_path / "ds"), "--validation-share",
                                      str(SHARE), "--codec", "h264", "--image-size", "64x36"])
    assert res.exit_code == 0, res.output
    assert "warning" in res.output and f"validation holds {val} of {total} episodes" in res.output
    res = CliRunner().invoke(_app(), ["publish", str(store.root), "--out", str(tmp_path / "ds"), "--validation-share",
                                      str(SHARE), "--codec", "h264", "--image-size", "64x36", "--json"])
    assert json.loads(res.stdout)["warnings"] == rep.warnings
    assert publish(store.root, tmp_path / "none", _pipe(**{"publish.validation_share": 0.0})).warnings == []


@pytest.mark.parametrize("layouts", [("segments", "collect")])
def test_merge_keeps_the_validation_split(store, tmp_path, layouts):  # noqa: F811
    inputs = []
    for layout in layouts:
        inputs.append(tmp_path / layout)
        publish(store.root, inputs[-1], _pipe(**{"publish.validation_share": SHARE, "publish.layout": layout}))
    res = CliRunner().invoke(_app(), ["merge", *map(str, inputs), "--out", str(tmp_path / "merged")])
    assert res.exit_code == 0, res.output
    want: dict[str, list[int]] = {}
    offset = 0
    for src in inputs:
        info = lerobot_fmt.read_info(src)
        for name, text in info["splits"].items():
            want.setdefault(name, []).extend(i + offset for i in split_indices(text, "here"))
        offset += info["total_episodes"]
    merged = lerobot_fmt.read_info(tmp_path / "merged")
    got = {k: split_indices(v, "here") for k, v in merged["splits"].items()}
    assert got == {k: sorted(v) for k, v in want.items()} and got["validation"]  # not all folded into train
    side = lerobot_fmt.read_sidecar(tmp_path / "merged").to_pylist()
    assert [i for i, r in enumerate(side) if r["split"] == "validation"] == got["validation"]
    assert lerobot_fmt.validate(tmp_path / "merged") == []

    info = json.loads((inputs[0] / "meta" / "info.json").read_text())  # as stock LeRobot writes it: train 0:N
    info["splits"] = {"train": f"0:{info['total_episodes']}"}
    (inputs[0] / "meta" / "info.json").write_text(json.dumps(info))
    lerobot_fmt.merge(inputs, tmp_path / "merged2")
    splits = lerobot_fmt.read_info(tmp_path / "merged2")["splits"]
    second_val = lerobot_fmt.read_info(inputs[1])["splits"]["validation"]
    second = [i + info["total_episodes"] for i in split_indices(second_val, "")]
    assert split_indices(splits["validation"], "here") == second  # only the second input's, shifted
    assert len(split_indices(splits["train"], "here")) == offset - len(second)
