"""The one rule for names that become paths: episode ids, camera names, dataset names, segment ids.

A name is 1..128 characters of ``A-Z a-z 0-9 . _ -``, starts with a letter or digit, and is not
``.`` or ``..`` (the leading-character rule already excludes both, and hidden names). Anything else
is refused at the edge (manifest, label file, CLI) with an ``invalid_id`` reject, so no later
``root / name`` can leave its root. ``safe_child`` is the second line of defence: every path a
store or dataset writes or deletes is resolved and checked to stay under its root.
"""

from __future__ import annotations

import re
from pathlib import Path

from .errors import LtdataError

MAX_ID_LENGTH = 128
ID_ALPHABET = "A-Z a-z 0-9 . _ -"
_ID_RE = re.compile(rf"[A-Za-z0-9][A-Za-z0-9._-]{{0,{MAX_ID_LENGTH - 1}}}")


def id_problem(value: object) -> str | None:
    """Why `value` is not a safe id (None when it is one)."""
    if not isinstance(value, str):
        return f"must be a string, got {type(value).__name__} {value!r:.60}"
    if not value:
        return "is empty"
    if len(value) > MAX_ID_LENGTH:
        return f"is {len(value)} characters long (at most {MAX_ID_LENGTH})"
    if not _ID_RE.fullmatch(value):
        return (f"{value!r:.80} has characters outside [{ID_ALPHABET}] or does not start with a letter or digit "
                "(names become file names)")
    return None


def is_safe_id(value: object) -> bool:
    return id_problem(value) is None


def check_id(value: object, what: str) -> str:
    """`value` itself when safe, else an LtdataError that names `what` (e.g. "episode id")."""
    problem = id_problem(value)
    if problem is not None:
        raise LtdataError(f"{what} {problem}")
    return value  # type: ignore[return-value]


def _resolve(path: Path) -> Path | None:
    """`path` with every symlink followed, or None for a symlink loop (Python 3.11 raises RuntimeError)."""
    try:
        return path.resolve()
    except (RuntimeError, OSError):
        return None


def is_within(path: str | Path, root: str | Path) -> bool:
    """True when `path`, resolved (symlinks followed), is `root` or lies under it (a symlink loop is not)."""
    resolved, base = _resolve(Path(path)), _resolve(Path(root))
    return resolved is not None and base is not None and (resolved == base or base in resolved.parents)


def safe_child(root: str | Path, *parts: str) -> Path:
    """`root / parts...`, refused unless it resolves strictly below `root` (never root itself)."""
    root = Path(root)
    path = root.joinpath(*parts)
    resolved, base = _resolve(path), _resolve(root)
    if resolved is None or base is None or base not in resolved.parents:
        raise LtdataError(f"{path}: refusing to write or delete outside {root}")
    return path
