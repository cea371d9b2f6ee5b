"""Checks on a raw episode's files before anything opens them.

A manifest names its files, and a manifest is not trusted: a path must stay inside its episode
folder (symlinks resolved) unless the pipeline allows outside paths, must be a regular file (a robot
log of ``/dev/zero`` or a FIFO would block or never end) and must fit the pipeline's size limits
(tables are read whole). Each failure is a reject that names the file and the manifest field.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from ..config import InputsConfig
from ..errors import RejectError
from ..schema import Reason, Stage

STAGE = Stage.INGEST
_KINDS = {stat.S_IFCHR: "a character device", stat.S_IFBLK: "a block device", stat.S_IFIFO: "a FIFO",
          stat.S_IFSOCK: "a socket", stat.S_IFDIR: "a directory"}


def printable(path: str | Path) -> str:
    """`path` as text that prints and encodes anywhere (undecodable bytes as \\x.. escapes)."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


class EpisodeFiles:
    """The files one manifest names, each checked on the way in (`file`)."""

    def __init__(self, episode_dir: Path, manifest: Path, cfg: InputsConfig):
        self.episode_dir, self.manifest, self.cfg = episode_dir, manifest, cfg
        self._real_root = os.path.realpath(episode_dir)

    def file(self, rel: str, field: str, limit_mb: float) -> Path:
        """`episode_dir / rel`, checked; a RejectError names `field` (a missing file passes: its reader
        reports it as ``missing_file``)."""
        path = self.episode_dir / rel
        if not self.cfg.allow_outside_paths:
            real = os.path.realpath(path)  # symlinks resolved; a link loop stays put and fails at stat below
            if not real.startswith(self._real_root + os.sep):
                raise RejectError(STAGE, str(self.manifest), field, Reason.PATH_OUTSIDE,
                                  f"{rel!r} leaves the episode folder (absolute, '..' or a symlink out); set "
                                  "inputs.allow_outside_paths = true to allow it")
        check_regular_file(path, field, limit_mb)
        return path


def check_regular_file(path: Path, record: str, limit_mb: float) -> None:
    """`path` is a regular file (symlinks followed) of at most `limit_mb` MiB (0: any size), or missing."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return
    except OSError as exc:  # a symlink loop, a file name too long, a component that is a file
        raise RejectError(STAGE, printable(path), record, Reason.UNREADABLE, f"cannot stat: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        kind = _KINDS.get(stat.S_IFMT(st.st_mode), "not a regular file")
        raise RejectError(STAGE, printable(path), record, Reason.NOT_A_FILE,
                          f"is {kind}; inputs must be regular files")
    if limit_mb > 0 and st.st_size > limit_mb * (1 << 20):
        raise RejectError(STAGE, printable(path), record, Reason.TOO_LARGE,
                          f"{st.st_size / (1 << 20):.1f} MiB is over the limit of {limit_mb:g} MiB "
                          "(inputs.max_table_mb / inputs.max_video_mb)")
