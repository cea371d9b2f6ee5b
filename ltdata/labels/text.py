"""Instruction text cleaning: the paper's rule (strip punctuation and extra whitespace, keep typos).

A batch is cleaned once per distinct string (labels repeat their commands a lot) with C-level
``str`` methods, and the same function cleans one live instruction, so the trainer and the robot
runner apply exactly what relabel-join applied. The rule, in order:

1. optional Unicode NFKC normalization (full-width letters -> ASCII, ligatures split, ...);
2. optional lowercasing;
3. apostrophes (' ’ ‘ ʼ) are deleted, so "don't" -> "dont" and 'the ‘red’ star' -> "the red star";
4. every other Unicode punctuation character (category P*), control character (Cc) and the ASCII
   symbols of ``string.punctuation`` ($ + < = > ^ ` | ~) become a space, so "top-left" -> "top left";
5. runs of whitespace (``str.split()``: ASCII and Unicode spaces) become one space; ends trimmed.

Nothing else changes: typos ("staryellow"), digits, letters of any script and emoji stay.
"""

from __future__ import annotations

import unicodedata
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

# Bump when the rule above changes: checkpoints record it to refuse a mismatched cleaning.
TEXT_RULE_VERSION = 1
_APOSTROPHES = "'’‘ʼ"
_ASCII_SYMBOLS = "$+<=>^`|~"


class _Table(dict):
    """str.translate table built lazily: each distinct character is classified once."""

    def __missing__(self, code: int) -> str | None:
        ch = chr(code)
        if ch in _APOSTROPHES:
            out = ""
        elif ch in _ASCII_SYMBOLS or unicodedata.category(ch)[0] == "P" or unicodedata.category(ch) == "Cc":
            out = " "
        else:
            out = None
        self[code] = out if out is not None else ch
        return self[code]


_TABLE = _Table()


def cleaning_spec(nfkc: bool, lowercase: bool) -> dict[str, Any]:
    """What the store records (and checkpoints copy) so live text gets the same cleaning."""
    return {"rule": "strip_punctuation_whitespace", "version": TEXT_RULE_VERSION, "nfkc": nfkc, "lowercase": lowercase}


def _clean_one(text: str, nfkc: bool, lowercase: bool) -> str:
    if nfkc:
        text = unicodedata.normalize("NFKC", text)
    if lowercase:
        text = text.lower()
    return " ".join(text.translate(_TABLE).split())


def clean_array(values: pa.Array | pa.ChunkedArray, *, nfkc: bool = False, lowercase: bool = False) -> pa.Array:
    """Clean every string (once per distinct value); nulls stay null."""
    if isinstance(values, pa.ChunkedArray):
        values = values.combine_chunks()
    if values.type != pa.string():
        values = values.cast(pa.string())
    encoded = values.dictionary_encode()
    cleaned = pa.array([_clean_one(t, nfkc, lowercase) for t in encoded.dictionary.to_pylist()], pa.string())
    return pc.take(cleaned, encoded.indices)


def clean_text(text: str, *, nfkc: bool = False, lowercase: bool = False) -> str:
    """One instruction, cleaned exactly like a label batch (for live language input)."""
    return _clean_one(text, nfkc, lowercase)


def clean_with_spec(values: pa.Array | pa.ChunkedArray, spec: dict[str, Any]) -> pa.Array:
    """Clean with a recorded spec (from the store or a checkpoint); refuses an unknown rule version."""
    from ..errors import LtdataError

    if spec.get("version") != TEXT_RULE_VERSION:
        raise LtdataError(f"text cleaning rule v{spec.get('version')} was recorded; this ltdata applies v{TEXT_RULE_VERSION}")
    return clean_array(values, nfkc=bool(spec.get("nfkc")), lowercase=bool(spec.get("lowercase")))
