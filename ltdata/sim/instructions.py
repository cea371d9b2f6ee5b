"""Instructions: sampling and enumerating them from a grammar, reading them back, and the int32[512]
UTF-8 encoding of the observation.

`generate` draws one sentence with the caller's random generator (so it is part of the seeded
episode), `phrasings` lists every sentence a wording can get, `parse_instruction` maps a sentence
back to what it names on a board (each sentence of the parity grammar has exactly one reading).
"""

from __future__ import annotations

import functools
import itertools

import numpy as np

from ..errors import LtdataError
from ..schema import INSTRUCTION_LENGTH
from . import constants as C
from .choices import Picker, exhaust
from .grammar import GRAMMARS, Wording

STYLES = tuple(GRAMMARS)


def _grammar(style: str):
    if style not in GRAMMARS:
        raise LtdataError(f"unknown instruction style {style!r}; choose from {', '.join(STYLES)}")
    return GRAMMARS[style]


def generate(rng: np.random.Generator, style: str, wording: Wording) -> str:
    return _grammar(style)(Picker(rng), wording)


@functools.lru_cache(maxsize=8192)
def phrasings(style: str, wording: Wording) -> tuple[str, ...]:
    """Every sentence the grammar can produce for this wording, sorted."""
    grammar = _grammar(style)
    return tuple(sorted(exhaust(lambda pick: grammar(pick, wording))))


def wordings(board: tuple[str, ...], families: tuple[str, ...] = C.BENCHMARK_FAMILIES + C.EXTRA_FAMILIES):
    """Every wording of the families on this board. separate: the avoid lists of one to three
    blocks (each named or grouped) and one of four (always a group word)."""
    pairs = list(itertools.permutations(board, 2))
    for f in families:
        if f == "block2block":
            yield from (Wording(f, a, b, board=board) for a, b in pairs)
        elif f == "block2absolutelocation":
            yield from (Wording(f, a, where=w, board=board) for a in board for w in C.ABSOLUTE_LOCATIONS)
        elif f == "block2relativelocation":
            yield from (Wording(f, a, where=d, distance=m, board=board)
                        for a in board for d in C.DIRECTIONS for m in C.RELATIVE_MAGNITUDES)
        elif f == "block2blockrelativelocation":
            yield from (Wording(f, a, b, s, board=board) for a, b in pairs for s in C.SIDE_OFFSETS)
        elif f == "separate":
            for a in board:
                others = [b for b in board if b != a]
                for k in range(1, min(3, len(others)) + 1):
                    yield from (Wording(f, a, v[0], avoid=v, board=board) for v in itertools.permutations(others, k))
                if len(others) >= 4:
                    yield Wording(f, a, others[0], avoid=tuple(others[:4]), board=board)
        elif f == "point2block":
            yield from (Wording(f, a, board=board) for a in board)
        else:
            raise LtdataError(f"unknown task family {f!r}")


def _strip(w: Wording) -> Wording:
    return Wording(w.family, w.block, w.other, w.where, w.distance, w.avoid)


def _collapse(said_by: list[Wording]) -> frozenset[Wording]:
    """The readings of a sentence from the wordings that produce it. separate sentences name only
    some of the avoid blocks (or none: "the group"): they read as the avoid lists' common prefix."""
    out = {_strip(w) for w in said_by if w.family != "separate"}
    by_block: dict[str, list[tuple[str, ...]]] = {}
    for w in said_by:
        if w.family == "separate":
            by_block.setdefault(w.block, []).append(w.avoid)
    for block, lists in by_block.items():
        prefix: tuple[str, ...] = ()
        for column in zip(*lists):
            if len(set(column)) > 1:
                break
            prefix += (column[0],)
        out.add(Wording("separate", block, prefix[0] if prefix else None, avoid=prefix))
    return frozenset(out)


@functools.lru_cache(maxsize=8)
def _readings(style: str, board: tuple[str, ...]) -> dict[str, frozenset[Wording]]:
    said_by: dict[str, list[Wording]] = {}
    for w in wordings(board):
        for s in phrasings(style, w):
            said_by.setdefault(s, []).append(w)
    return {s: _collapse(ws) for s, ws in said_by.items()}


def parse_instruction(text: str, board: tuple[str, ...], style: str = "parity") -> list[Wording]:
    """Every reading of the sentence on this board (empty: the grammar cannot produce it)."""
    return sorted(_readings(style, tuple(board)).get(text, ()), key=repr)


def encode_instruction(text: str) -> np.ndarray:
    """UTF-8 bytes, zero padded to INSTRUCTION_LENGTH, int32 (the Language-Table convention)."""
    data = text.encode("utf-8")
    if len(data) > INSTRUCTION_LENGTH:
        raise LtdataError(f"instruction is {len(data)} bytes, longer than {INSTRUCTION_LENGTH}: {text[:60]!r}...")
    out = np.zeros(INSTRUCTION_LENGTH, dtype=np.int32)
    out[: len(data)] = np.frombuffer(data, dtype=np.uint8)
    return out


def decode_instruction(codes: np.ndarray) -> str:
    raw = np.asarray(codes).astype(np.uint8).tobytes()
    return raw.split(b"\x00", 1)[0].decode("utf-8", errors="replace")
