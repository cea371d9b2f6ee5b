"""Synonym-based instruction generator and the int32[512] UTF-8 instruction encoding.

Every family has templates over synonym sets (verbs, prepositions, block, location, direction and
side phrases); `generate` picks one combination with the caller's random generator, so the
instruction is part of the seeded episode. `templates_for` enumerates every phrasing for coverage.
"""

from __future__ import annotations

import itertools

import numpy as np

from ..errors import LtdataError
from ..schema import INSTRUCTION_LENGTH

VERBS = ("push the", "move the", "slide the", "put the")
TO = ("to the", "towards the", "close to the", "next to the")
SHAPE_WORDS = {
    "moon": ("moon", "crescent"),
    "cube": ("cube", "square"),
    "star": ("star",),
    "pentagon": ("pentagon",),
    "circle": ("circle",),
    "triangle": ("triangle",),
    "heart": ("heart",),
    "hexagon": ("hexagon",),
}
LOCATION_WORDS = {
    "top": ("top of the board", "top edge of the board", "top center of the board"),
    "top_left": ("top left corner", "top left of the board", "upper left corner"),
    "top_right": ("top right corner", "top right of the board", "upper right corner"),
    "center": ("middle of the board", "center of the board", "center"),
    "center_left": ("left side of the board", "center left", "middle of the left side"),
    "center_right": ("right side of the board", "center right", "middle of the right side"),
    "bottom": ("bottom of the board", "bottom edge of the board", "bottom center of the board"),
    "bottom_left": ("bottom left corner", "bottom left of the board", "lower left corner"),
    "bottom_right": ("bottom right corner", "bottom right of the board", "lower right corner"),
}
DIRECTION_WORDS = {
    "up": ("up", "upwards"),
    "down": ("down", "downwards"),
    "left": ("left", "to the left"),
    "right": ("right", "to the right"),
    "up_left": ("up and to the left", "diagonally up and left"),
    "up_right": ("up and to the right", "diagonally up and right"),
    "down_left": ("down and to the left", "diagonally down and left"),
    "down_right": ("down and to the right", "diagonally down and right"),
}
AMOUNT_WORDS = ("", "slightly ", "a bit ", "a little ")
SIDE_WORDS = {
    "top": ("top side of the", "top of the", "above the"),
    "bottom": ("bottom side of the", "bottom of the", "below the"),
    "left": ("left side of the", "left of the"),
    "right": ("right side of the", "right of the"),
    "top_left": ("top left side of the", "top left of the"),
    "top_right": ("top right side of the", "top right of the"),
    "bottom_left": ("bottom left side of the", "bottom left of the"),
    "bottom_right": ("bottom right side of the", "bottom right of the"),
}
SEPARATE_VERBS = ("separate the", "pull the", "move the", "push the")
SEPARATE_FROM = ("from the", "away from the", "apart from the")
SEPARATE_REST = ("rest of the blocks", "other blocks", "group")
POINT_VERBS = ("move your arm to the", "point at the", "go to the", "touch the")


def block_phrases(block: str) -> tuple[str, ...]:
    colour, shape = block.split("_", 1)
    return tuple(f"{colour} {w}" for w in SHAPE_WORDS[shape])


def templates_for(family: str, block: str, other: str | None = None, where: str | None = None) -> list[str]:
    """Every phrasing of one task condition (the generator samples one of these)."""
    b = block_phrases(block)
    o = block_phrases(other) if other else ("",)
    if family == "block2block":
        return [f"{v} {x} {t} {y}" for v, x, t, y in itertools.product(VERBS, b, TO, o)]
    if family == "block2absolutelocation":
        return [f"{v} {x} {t} {w}" for v, x, t, w in itertools.product(VERBS, b, TO, LOCATION_WORDS[where])]
    if family == "block2relativelocation":
        return [f"{v} {x} {a}{d}" for v, x, a, d in itertools.product(VERBS, b, AMOUNT_WORDS, DIRECTION_WORDS[where])]
    if family == "block2blockrelativelocation":
        return [f"{v} {x} to the {s} {y}" for v, x, s, y in itertools.product(VERBS, b, SIDE_WORDS[where], o)]
    if family == "separate":
        return [f"{v} {x} {f} {y}" for v, x, f, y in itertools.product(SEPARATE_VERBS, b, SEPARATE_FROM, o + SEPARATE_REST)]
    if family == "point2block":
        return [f"{v} {x}" for v, x in itertools.product(POINT_VERBS, b)]
    raise LtdataError(f"unknown task family {family!r}")


def generate(rng: np.random.Generator, family: str, block: str, other: str | None = None, where: str | None = None) -> str:
    options = templates_for(family, block, other, where)
    return options[int(rng.integers(len(options)))]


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
