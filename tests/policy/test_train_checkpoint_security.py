"""`ltdata train --resume` never runs code from a checkpoint: policy.json's fingerprint is checked
first, train_state.pt is read with torch's restricted unpickler, and a crafted file is refused
(and its payload, which a plain `torch.load` would run, provably did not run)."""

from __future__ import annotations

import ast
import os
import pickle
from pathlib import Path

import pytest
import torch

from ltdata.errors import InputError, LtdataError
from ltdata.policy.train import train

from .test_train_loader import toy_dataset  # noqa: F401  (module fixture)
from .test_train_loop import tiny_config

ROOT = Path(__file__).resolve().parents[2]


class Payload:
    """Unpickling this calls os.mkdir(marker): the shape of a code-running pickle."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.mkdir, (str(self.marker),)


@pytest.fixture(scope="module")
def trained(toy_dataset, tmp_path_factory):  # noqa: F811
    run = tmp_path_factory.mktemp("ckpt") / "run"
    train(toy_dataset, run, tiny_config(2))
    return run


def _fresh_run(trained: Path, tmp_path: Path) -> Path:
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    return run


def _genuine_fields(last: Path) -> dict:
    return torch.load(last / "train_state.pt", map_location="cpu", weights_only=True)


@pytest.mark.parametrize("form", ["torch_zip", "legacy_pickle"])
def test_a_crafted_train_state_is_refused_without_running_it(toy_dataset, trained, tmp_path, form):  # noqa: F811
    run = _fresh_run(trained, tmp_path)
    last = run / "checkpoints" / "last"
    marker = tmp_path / "payload_ran"
    crafted = {**_genuine_fields(last), "optimizer": Payload(marker)}  # every field right but one
    if form == "torch_zip":
        torch.save(crafted, last / "train_state.pt")
    else:
        (last / "train_state.pt").write_bytes(pickle.dumps(crafted, protocol=2))
    with pytest.raises(InputError, match="train_state.pt: refused: not a plain tensor state file"):
        train(toy_dataset, run, tiny_config(4), resume=True)
    assert not marker.exists()
    # the file is a real payload: an unrestricted load runs it (what `weights_only=False` did before)
    if form == "torch_zip":
        torch.load(last / "train_state.pt", map_location="cpu", weights_only=False)
    else:
        pickle.loads((last / "train_state.pt").read_bytes())
    assert marker.is_dir()


def test_the_fingerprint_is_checked_before_train_state_is_read(toy_dataset, trained, tmp_path):  # noqa: F811
    run = _fresh_run(trained, tmp_path)
    marker = tmp_path / "payload_ran"
    torch.save({"optimizer": Payload(marker)}, run / "checkpoints" / "last" / "train_state.pt")
    other = tiny_config(4)
    other.lr = 1e-4
    with pytest.raises(LtdataError, match="another config"):
        train(toy_dataset, run, other, resume=True)
    assert not marker.exists()


@pytest.mark.parametrize("damage", ["garbage", "missing_field", "wrong_type", "other_step"])
def test_a_damaged_train_state_is_one_clear_error(toy_dataset, trained, tmp_path, damage):  # noqa: F811
    run = _fresh_run(trained, tmp_path)
    path = run / "checkpoints" / "last" / "train_state.pt"
    state = _genuine_fields(path.parent)
    if damage == "garbage":
        path.write_bytes(b"\x00not a torch file at all" * 10)
    elif damage == "missing_field":
        torch.save({k: v for k, v in state.items() if k != "torch_rng"}, path)
    elif damage == "wrong_type":
        torch.save({**state, "step": "two"}, path)
    else:
        torch.save({**state, "step": 7}, path)
    expect = {"garbage": "not a plain tensor state file", "missing_field": "missing or mistyped field.*torch_rng",
              "wrong_type": "missing or mistyped field.*step", "other_step": "does not belong"}[damage]
    with pytest.raises(InputError, match=expect):
        train(toy_dataset, run, tiny_config(4), resume=True)


def test_a_genuine_train_state_loads_restricted_and_resumes(toy_dataset, trained, tmp_path):  # noqa: F811
    state = _genuine_fields(trained / "checkpoints" / "last")  # weights_only=True: plain tensors/containers only
    assert state["torch_rng"].dtype == torch.uint8 and state["step"] == 2
    assert train(toy_dataset, _fresh_run(trained, tmp_path), tiny_config(3), resume=True).steps == 3


def test_no_unrestricted_unpickling_on_the_policy_and_robot_load_paths():
    """Every torch.load in ltdata/policy and ltdata/robot passes weights_only=True; nothing there
    imports pickle or asks numpy for pickles."""
    found = []
    for path in sorted((ROOT / "ltdata" / "policy").glob("*.py")) + sorted((ROOT / "ltdata" / "robot").glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
                assert not {"pickle", "dill", "cloudpickle", "joblib"} & set(names), f"{path}: imports {names}"
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
                kw = {k.arg: k.value for k in node.keywords}
                if node.func.attr == "load" and ast.unparse(node.func.value) == "torch":
                    ok = isinstance(kw.get("weights_only"), ast.Constant) and kw["weights_only"].value is True
                    assert ok, f"{path}:{node.lineno}: torch.load without weights_only=True"
                    found.append(f"{path.name}:{node.lineno}")
                if "allow_pickle" in kw:
                    assert isinstance(kw["allow_pickle"], ast.Constant) and kw["allow_pickle"].value is False
    assert len(found) >= 2  # checkpoint.py and lava.py: the scan saw them
