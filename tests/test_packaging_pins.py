"""ltdata's declared requirements admit the environments it is tested in: the pinned dev/CI set
(requirements/dev.txt, Python 3.11) and the newest stock LeRobot (requirements/lerobot-newest.txt, Python 3.12)."""

from __future__ import annotations

import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]


def _pins(name: str) -> dict[str, Version]:
    """`package==version` lines of a requirements file, by canonical name."""
    pins = {}
    for line in (REPO / "requirements" / name).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line and not line.startswith("-"):
            req = Requirement(line)
            (spec,) = req.specifier
            assert spec.operator == "==", f"{name}: {line!r} is not an exact pin"
            pins[canonicalize_name(req.name)] = Version(spec.version)
    return pins


def _declared(python: str, extras: tuple[str, ...] | None = None) -> list[Requirement]:
    """pyproject's requirements (the base ones and `extras`, default all) that apply on `python`."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    groups = project["optional-dependencies"]
    lines = list(project["dependencies"]) if extras is None else []
    for extra in groups if extras is None else extras:
        lines += groups[extra]
    reqs = [Requirement(line) for line in lines]
    return [r for r in reqs if r.marker is None or r.marker.evaluate({"python_version": python})]


def _outside(reqs: list[Requirement], pins: dict[str, Version]) -> list[str]:
    return [f"{r} does not admit {pins[canonicalize_name(r.name)]}" for r in reqs
            if canonicalize_name(r.name) in pins and not r.specifier.contains(pins[canonicalize_name(r.name)], True)]


def test_the_dev_pins_satisfy_every_declared_requirement_on_python_311():
    pins = _pins("dev.txt")
    assert pins["lerobot"] == Version("0.4.4")
    assert not _outside(_declared("3.11"), pins)


def test_the_lerobot_extra_admits_the_newest_stock_lerobot_on_python_312():
    pins = _pins("lerobot-newest.txt")
    assert pins["lerobot"] >= Version("0.6")
    reqs = _declared("3.12", ("lerobot",))
    assert any(canonicalize_name(r.name) == "lerobot" for r in reqs)
    assert not _outside(reqs, pins)
