"""Crash-safe files: atomic writes (temp file + rename), whole-directory replacement, output
directories, and the content hashes and fingerprints that decide what a re-run redoes.

Every writer in ltdata goes through these, so a crash never leaves a half file that a later run
would trust. (`ltdata.store` re-exports them with the store's own paths.)
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import xxhash

from . import __version__
from .errors import OutputError

__all__ = ["atomic_write_bytes", "atomic_write_json", "atomic_write_parquet", "ensure_output_dir", "fingerprint",
           "hash_file", "new_tmp_dir", "remove_leftover_dirs", "replace_dir"]


# ---------------------------------------------------------------------------- atomic writes


def _tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def atomic_write_json(path: Path, obj: Any, *, indent: int | None = 2) -> None:
    """Readable by default; `indent=None` for hot per-episode files (only then json uses its C encoder)."""
    atomic_write_bytes(path, (json.dumps(obj, indent=indent, sort_keys=True) + "\n").encode())


def atomic_write_parquet(path: Path, table: pa.Table, **kwargs: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    pq.write_table(table, tmp, **kwargs)
    os.replace(tmp, path)


def replace_dir(tmp_dir: Path, final_dir: Path) -> None:
    """Move a fully written directory into place, replacing an older one."""
    trash = None
    if final_dir.exists():
        trash = final_dir.with_name(f".{final_dir.name}.old-{os.getpid()}")
        os.replace(final_dir, trash)
    os.replace(tmp_dir, final_dir)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)


def new_tmp_dir(parent: Path, name: str) -> Path:
    """A private temp dir beside its final place; once renamed it is an output, so it gets the mode a
    plain mkdir would give (mkdtemp's 0700 would hide checkpoints and datasets from group and others)."""
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp-", dir=parent))
    tmp.chmod(0o777 & ~_umask())
    return tmp


@functools.cache
def _umask() -> int:
    """The process umask, read once (setting it to read it is not thread-safe, so never again later)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def remove_leftover_dirs(parent: Path) -> None:
    """Temp and replaced directories (`new_tmp_dir`, `replace_dir`) that a crashed writer left in `parent`."""
    if parent.is_dir():
        for p in parent.iterdir():
            if p.name.startswith(".") and (".tmp-" in p.name or ".old-" in p.name) and p.is_dir():
                shutil.rmtree(p, ignore_errors=True)


def ensure_output_dir(path: str | Path, what: str) -> bool:
    """Create the output directory `path` (True if this call created it); a clear OutputError if it cannot be."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: is a file, not a {what} directory; choose another output")
    try:
        path.mkdir(parents=True)
        return True
    except FileExistsError:
        if not path.is_dir():
            raise OutputError(f"{path}: exists and is not a {what} directory; choose another output") from None
        return False
    except OSError as exc:
        raise OutputError(f"{path}: cannot create the {what} directory: {exc.strerror}") from None


# ---------------------------------------------------------------------------- fingerprints


def hash_file(path: Path, chunk: int = 1 << 22) -> str:
    """Content hash (xxh3-128: hashing must cost far less than demuxing the same file)."""
    h = xxhash.xxh3_128()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def fingerprint(config: Any, input_hashes: Iterable[str] = ()) -> str:
    """Hash of (ltdata version, config, input hashes): a change in any of them redoes the work."""
    h = hashlib.sha256()
    h.update(__version__.encode())
    h.update(json.dumps(config, sort_keys=True, default=str).encode())
    for item in input_hashes:
        h.update(item.encode())
    return h.hexdigest()[:32]
