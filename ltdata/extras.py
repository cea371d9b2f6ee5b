"""Optional dependencies (the extras in pyproject.toml), imported by one rule.

A missing extra is one line that names its `pip install` command, never a bare ModuleNotFoundError
from deep inside a stage. Libraries that talk at import time are quiet by default: TensorFlow's C++
and absl logs (unless the user set TF_CPP_MIN_LOG_LEVEL or a log level), pybullet's build banner.

Modules that need an extra at import time write ``from ..extras import torch`` (or ``pybullet``,
``tensorflow``, ...): the name is imported through `require_extra` on first use.
"""

from __future__ import annotations

import ctypes
import importlib
import logging
import os
import sys
from types import ModuleType

from .errors import UsageError

# module -> (extra that installs it, what needs it): the names `from ltdata.extras import X` knows
EXTRAS: dict[str, tuple[str, str]] = {
    "torch": ("train", "training and checkpoint policies"),
    "pybullet": ("sim", "the simulator"),
    "tensorflow": ("rlds", "RLDS datasets"),
    "tensorflow_datasets": ("rlds", "RLDS datasets"),
    "lerobot": ("lerobot", "the LeRobot library"),
    "mcap": ("mcap", "MCAP robot logs"),
    "xarm": ("robot", "the xArm robot"),
}
_TENSORFLOW = ("tensorflow", "tensorflow_datasets")


class MissingExtraError(UsageError, ImportError):
    """An optional dependency is not installed (still an ImportError for code that probes for it)."""


def install_line(extra: str) -> str:
    """The install command of one extra; ltdata installs from its checkout (it is not on PyPI)."""
    return f'pip install ".[{extra}]"'


def require_extra(module: str, extra: str, what: str) -> ModuleType:
    """`module` imported, or one clear line: `what` needs it and the pip line that installs it."""
    top = module.split(".")[0]
    try:
        if top in _TENSORFLOW:
            quiet_tensorflow()
        if top == "pybullet":
            import_quietly("pybullet")
        return importlib.import_module(module)
    except ImportError as exc:
        raise MissingExtraError(f"{what}: needs {top}, which is not installed ({exc}); "
                                f"install it with {install_line(extra)}") from None


def quiet_tensorflow() -> None:
    """Keep TensorFlow's C++ info/warning lines and absl's INFO logs off the terminal, unless the user chose."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    for name in ("absl", "tensorflow"):
        logger = logging.getLogger(name)
        if logger.level == logging.NOTSET:
            logger.setLevel(logging.WARNING)


def import_quietly(module: str) -> ModuleType:
    """Import a module that prints a banner from C at import (pybullet's build time, on stderr) with fds 1
    and 2 sent to /dev/null; Python errors still arrive as exceptions."""
    if sys.modules.get(module) is not None:
        return sys.modules[module]
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
        return importlib.import_module(module)
    finally:
        ctypes.CDLL(None).fflush(None)  # C stdio may still hold the banner: let it drain into /dev/null
        for fd, copy in ((1, saved[0]), (2, saved[1])):
            os.dup2(copy, fd)
            os.close(copy)


def __getattr__(name: str) -> ModuleType:
    """`from ltdata.extras import torch`: the module, or a MissingExtraError naming the pip line."""
    if name not in EXTRAS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    extra, what = EXTRAS[name]
    return require_extra(name, extra, what)
