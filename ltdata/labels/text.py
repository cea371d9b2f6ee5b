"""Instruction text cleaning: the paper's rule (strip punctuation and extra whitespace, keep typos).

The rule is defined once, by ``_clean_one`` (``str`` methods), which also cleans one live
instruction, so the trainer and the robot runner apply exactly what relabel-join applied. A batch
is cleaned once per distinct string; distinct ASCII strings (nearly all of them, in practice) go
through a byte table compiled from that same rule and vectorized over the UTF-8 buffer with numpy
(no Python per string), the others through ``_clean_one``. The rule, in order:

1. optional Unicode NFKC normalization (full-width letters -> ASCII, ligatures split, ...);
2. optional lowercasing;
3. apostrophes (' ’ ‘ ʼ) are deleted, so "don't" -> "dont" and 'the ‘red’ star' -> "the red star";
4. invisible format characters (category Cf: zero-width spaces and joiners, bidi controls such as
   U+202E, soft hyphens, BOMs) are deleted: they are noise a reader never sees, and left in they
   would make "red" and "re\u200bd" two instructions or reorder the text on screen (rule v2);
5. every other Unicode punctuation character (category P*), control character (Cc) and the ASCII
   symbols of ``string.punctuation`` ($ + < = > ^ ` | ~) become a space, so "top-left" -> "top left";
6. runs of whitespace (``str.split()``: ASCII and Unicode spaces) become one space; ends trimmed.

Nothing else changes: typos ("staryellow"), digits, letters of any script and emoji stay. A spec
recorded by an older ltdata (rule v1: step 4 not applied) is still applied as recorded.
"""

from __future__ import annotations

import unicodedata
from functools import lru_cache
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

# Bump when the rule above changes: checkpoints record it to refuse a mismatched cleaning.
TEXT_RULE_VERSION = 2
RULE_VERSIONS = (1, 2)  # versions a recorded spec may name (v1: format characters kept)
_APOSTROPHES = "'’‘ʼ"
_ASCII_SYMBOLS = "$+<=>^`|~"


class _Table(dict):
    """str.translate table built lazily: each distinct character is classified once."""

    def __init__(self, delete_format: bool):
        super().__init__()
        self.delete_format = delete_format

    def __missing__(self, code: int) -> str | None:
        ch = chr(code)
        category = unicodedata.category(ch)
        if ch in _APOSTROPHES or (self.delete_format and category == "Cf"):
            out = ""
        elif ch in _ASCII_SYMBOLS or category[0] == "P" or category == "Cc":
            out = " "
        else:
            out = None
        self[code] = out if out is not None else ch
        return self[code]


_TABLES = {1: _Table(delete_format=False), 2: _Table(delete_format=True)}


def cleaning_spec(nfkc: bool, lowercase: bool) -> dict[str, Any]:
    """What the store records (and checkpoints copy) so live text gets the same cleaning."""
    return {"rule": "strip_punctuation_whitespace", "version": TEXT_RULE_VERSION, "nfkc": nfkc, "lowercase": lowercase}


def _clean_one(text: str, nfkc: bool, lowercase: bool, version: int = TEXT_RULE_VERSION) -> str:
    if nfkc:
        text = unicodedata.normalize("NFKC", text)
    if lowercase:
        text = text.lower()
    return " ".join(text.translate(_TABLES[version]).split())


_SEP = b"\xff"  # never in UTF-8 text: separates the strings of a batch in one buffer


@lru_cache(maxsize=4)
def _byte_table(nfkc: bool, lowercase: bool) -> tuple[bytes, bytes]:
    """The rule on ASCII bytes, read off ``_clean_one``: a ``bytes.translate`` table (whitespace and
    punctuation -> space, case folded if asked) and the bytes it deletes. Bytes >= 128 are kept."""
    table, deleted = bytearray(range(256)), bytearray()
    for code in range(128):
        middle = _clean_one(f"x{chr(code)}x", nfkc, lowercase)[1:-1]
        if middle:
            table[code] = ord(middle)
        else:
            deleted.append(code)
    return bytes(table), bytes(deleted)


def _clean_bytes(values: pa.Array, nfkc: bool, lowercase: bool) -> pa.Array:
    """The rule on ASCII strings, for a whole batch in a few C-level passes over one buffer.

    The strings are joined with a separator, translated (and deleted) byte by byte with the
    rule's table, then numpy drops each space that follows a space or a separator and each space
    before a separator, and the separators' positions give the new offsets. A string with bytes
    >= 128 gets a meaningless result here (its multi-byte characters are left alone, so it stays
    valid UTF-8); the caller cleans those with ``_clean_one``.
    """
    n = len(values)
    if n == 0:
        return pa.array([], pa.string())
    whole = pa.ListArray.from_arrays(pa.array([0, n], pa.int32()), values.cast(pa.binary()))
    table, deleted = _byte_table(nfkc, lowercase)
    b = np.frombuffer((_SEP + pc.binary_join(whole, _SEP)[0].as_py() + _SEP).translate(table, deleted), np.uint8)
    space = b == 32
    after_blank = np.empty_like(space)
    after_blank[0] = True
    after_blank[1:] = space[:-1] | (b[:-1] == _SEP[0])
    b = b[~(space & after_blank)]  # runs -> their first space; leading spaces gone
    before_sep = np.zeros(b.size, bool)
    before_sep[:-1] = b[1:] == _SEP[0]
    b = b[~((b == 32) & before_sep)]  # trailing spaces gone
    is_sep = b == _SEP[0]
    seps = np.flatnonzero(is_sep)
    offsets = seps - np.arange(seps.size)
    buffers = [None, pa.py_buffer(offsets), pa.py_buffer(b[~is_sep].tobytes())]
    return pa.Array.from_buffers(pa.large_string(), n, buffers).cast(pa.string())


def clean_encoded(values: pa.Array | pa.ChunkedArray, *, nfkc: bool = False, lowercase: bool = False,
                  version: int = TEXT_RULE_VERSION) -> tuple[pa.DictionaryArray, pa.DictionaryArray]:
    """(raw, cleaned) as dictionary arrays sharing their indices: each distinct string cleaned once,
    vectorized for ASCII ones (no ASCII character is a format character, so the byte table is the
    same for every rule version). The cleaned dictionary may repeat a value (two raw texts, one cleaning)."""
    if isinstance(values, pa.ChunkedArray):
        values = values.combine_chunks()
    if values.type != pa.string():
        values = values.cast(pa.string())
    raw = values.dictionary_encode()
    distinct = raw.dictionary
    cleaned = _clean_bytes(distinct, nfkc, lowercase)
    other = np.flatnonzero(~pc.string_is_ascii(distinct).to_numpy(zero_copy_only=False))
    if other.size:  # NFKC and the full Unicode classes: the rule itself, per distinct non-ASCII string
        slow = pa.array([_clean_one(t, nfkc, lowercase, version) for t in distinct.take(pa.array(other)).to_pylist()],
                        pa.string())
        pick = np.arange(len(distinct))
        pick[other] = len(distinct) + np.arange(other.size)
        cleaned = pa.concat_arrays([cleaned, slow]).take(pa.array(pick))
    return raw, pa.DictionaryArray.from_arrays(raw.indices, cleaned)


def clean_array(values: pa.Array | pa.ChunkedArray, *, nfkc: bool = False, lowercase: bool = False,
                version: int = TEXT_RULE_VERSION) -> pa.Array:
    """Clean every string (see ``clean_encoded``); nulls stay null."""
    cleaned = clean_encoded(values, nfkc=nfkc, lowercase=lowercase, version=version)[1]
    return pc.take(cleaned.dictionary, cleaned.indices)


def clean_text(text: str, *, nfkc: bool = False, lowercase: bool = False) -> str:
    """One instruction, cleaned exactly like a label batch (for live language input)."""
    return _clean_one(text, nfkc, lowercase)


def clean_with_spec(values: pa.Array | pa.ChunkedArray, spec: dict[str, Any]) -> pa.Array:
    """Clean with a recorded spec (from the store or a checkpoint), by the rule version it names;
    refuses a version this ltdata does not know."""
    from ..errors import LtdataError

    version = spec.get("version")
    if version not in RULE_VERSIONS:
        raise LtdataError(f"text cleaning rule v{version} was recorded; this ltdata applies "
                          f"v{', v'.join(map(str, RULE_VERSIONS))}")
    return clean_array(values, nfkc=bool(spec.get("nfkc")), lowercase=bool(spec.get("lowercase")), version=version)
