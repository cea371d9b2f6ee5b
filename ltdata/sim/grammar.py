"""The two instruction grammars: word lists, synonym rules and sentence patterns.

"parity" is the public Language-Table generator (its reward classes' synonym sets and patterns,
written here as data); "ltdata" is ours, with more shape words and location phrases. Each grammar
is a function of a chooser (`choices.Picker` samples, `choices.exhaust` enumerates) and a
`Wording`: what the sentence must name and the board it is said on (names depend on the board).
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..errors import LtdataError


@dataclass(frozen=True)
class Wording:
    """What an instruction names. `distance` is block2relativelocation's near/far; `avoid` is
    separate's blocks to move away from, nearest first (an empty tuple when they go unnamed)."""

    family: str
    block: str
    other: str | None = None
    where: str | None = None
    distance: str | None = None
    avoid: tuple[str, ...] = ()
    board: tuple[str, ...] = ()


def _split(block: str) -> tuple[str, str]:
    colour, shape = block.split("_", 1)
    return colour, shape


# --- parity: the public generator -----------------------------------------------------------------
PUSH_VERBS = ("push the", "move the", "slide the", "put the")
PREPOSITIONS = ("to the", "towards the", "close to the", "next to the")
POINT_PREPOSITIONS = ("point next to the", "point close to the", "point to the", "point at the",
                      "move the arm next to the", "move the arm close to the", "move the arm to the",
                      "move your arm next to the", "move your arm close to the", "move your arm to the",
                      "move next to the", "move close to the", "move to the")
LOCATION_SYNONYMS = {
    "top": ("top side", "top", "towards your base"),
    "top_left": ("top left of the board", "top left", "upper left corner", "top left corner"),
    "top_right": ("top right of the board", "top right", "upper right corner", "top right corner"),
    "center": ("middle of the board", "center of the board", "center", "middle"),
    "center_left": ("left side of the board", "center left", "left side"),
    "center_right": ("right side of the board", "center right", "right side"),
    "bottom": ("bottom side", "bottom"),
    "bottom_left": ("bottom left of the board", "bottom left", "lower left corner", "bottom left corner"),
    "bottom_right": ("bottom right of the board", "bottom right", "lower right corner", "bottom right corner"),
}
RELATIVE_VERBS = ("move the", "push the", "slide the")
SLIGHTLY = ("slightly", "a bit", "a little", "a little bit", "somewhat")
DIRECTION_SYNONYMS = {"up": ("up", "upwards"), "down": ("down", "downwards"),
                      "left": ("to the left", "left"), "right": ("to the right", "right")}
DIAGONAL_PATTERNS = ("{} and {}", "{} and then {}", "diagonally {} and {}", "{} and {} diagonally")
SIDE_SYNONYMS = {
    "top": ("above the", "to the top side of the", "to the top of the"),
    "bottom": ("below the", "to the bottom side of the", "to the bottom of the"),
    "left": ("just left of the", "to the left of the", "left of the", "to the left side of the"),
    "right": ("just right of the", "to the right of the", "right of the", "to the right side of the"),
    "top_left": ("to the top left side of the", "to the top left of the", "diagonally up and to the left of the"),
    "top_right": ("to the top right side of the", "to the top right of the", "diagonally up and to the right of the"),
    "bottom_left": ("to the bottom left side of the", "to the bottom left of the",
                    "diagonally down and to the left of the"),
    "bottom_right": ("to the bottom right side of the", "to the bottom right of the",
                     "diagonally down and to the right of the"),
}
SEPARATE_TEMPLATES = ("pull the {} apart from the {}", "move the {} away from the {}", "separate the {} from the {}")
GROUP_SYNONYMS = ("group", "clump", "group of blocks")


@functools.lru_cache(maxsize=4096)
def parity_names(block: str, board: tuple[str, ...]) -> tuple[str, ...]:
    """"red block" when it is the only red one on the board, "moon" when it is the only moon, and
    always "red moon"."""
    colour, shape = _split(block)
    colours = collections.Counter(_split(b)[0] for b in board)
    shapes = collections.Counter(_split(b)[1] for b in board)
    names = [f"{colour} block"] if colours[colour] == 1 else []
    if shapes[shape] == 1:
        names.append(shape)
    return tuple(names + [f"{colour} {shape}"])


def _parity_direction(pick: Any, where: str) -> str:
    if "_" in where:
        first, second = where.split("_")
        a, b = pick.choice(DIRECTION_SYNONYMS[first]), pick.choice(DIRECTION_SYNONYMS[second])
        return pick.choice(DIAGONAL_PATTERNS).format(a, b)
    return pick.choice(DIRECTION_SYNONYMS[where])


def _parity_avoid(pick: Any, avoid: list[str]) -> str:
    """One name, "a and b", "a, b, and c" or a group word (three: either; four or more: a group
    word). The public sampler's "rest of the blocks" case is always overwritten by these."""
    if len(avoid) == 1:
        return avoid[0]
    if len(avoid) == 2:
        return f"{avoid[0]} and {avoid[1]}"
    if len(avoid) == 3:
        return pick.choice([f"{avoid[0]}, {avoid[1]}, and {avoid[2]}", pick.choice(GROUP_SYNONYMS)])
    return pick.choice(GROUP_SYNONYMS)


def parity_sentence(pick: Any, w: Wording) -> str:
    def name(b: str) -> str:
        return pick.choice(parity_names(b, w.board))

    f = w.family
    if f == "block2block":
        return f"{pick.choice(PUSH_VERBS)} {name(w.block)} {pick.choice(PREPOSITIONS)} {name(w.other)}"
    if f == "block2absolutelocation":
        return f"{pick.choice(PUSH_VERBS)} {name(w.block)} to the {pick.choice(LOCATION_SYNONYMS[w.where])}"
    if f == "block2relativelocation":
        verb, block, direction = pick.choice(RELATIVE_VERBS), name(w.block), _parity_direction(pick, w.where)
        if w.distance == "far":
            return f"{verb} {block} {direction}"
        form = pick.choice(("first", "before", "after"))
        if form == "first":
            return f"slightly {verb} {block} {direction}"
        if form == "before":
            return f"{verb} {block} {pick.choice(SLIGHTLY)} {direction}"
        return f"{verb} {block} {direction} {pick.choice(SLIGHTLY)}"
    if f == "block2blockrelativelocation":
        return f"{pick.choice(PUSH_VERBS)} {name(w.block)} {pick.choice(SIDE_SYNONYMS[w.where])} {name(w.other)}"
    if f == "separate":
        block = name(w.block)
        return pick.choice(SEPARATE_TEMPLATES).format(block, _parity_avoid(pick, [name(b) for b in w.avoid]))
    if f == "point2block":
        return f"{pick.choice(POINT_PREPOSITIONS)} {name(w.block)}"
    raise LtdataError(f"unknown task family {f!r}")


# --- ltdata: our richer phrasing ------------------------------------------------------------------
VERBS = PUSH_VERBS
SHAPE_WORDS = {"moon": ("moon", "crescent"), "cube": ("cube", "square"), "star": ("star",), "pentagon": ("pentagon",),
               "circle": ("circle",), "triangle": ("triangle",), "heart": ("heart",), "hexagon": ("hexagon",)}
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
    "up": ("up", "upwards"), "down": ("down", "downwards"),
    "left": ("left", "to the left"), "right": ("right", "to the right"),
    "up_left": ("up and to the left", "diagonally up and left"),
    "up_right": ("up and to the right", "diagonally up and right"),
    "down_left": ("down and to the left", "diagonally down and left"),
    "down_right": ("down and to the right", "diagonally down and right"),
}
AMOUNT_WORDS = {"near": ("slightly ", "a bit ", "a little "), "far": ("", "far ")}
SIDE_WORDS = {
    "top": ("to the top side of the", "to the top of the", "above the"),
    "bottom": ("to the bottom side of the", "to the bottom of the", "below the"),
    "left": ("to the left side of the", "to the left of the"),
    "right": ("to the right side of the", "to the right of the"),
    "top_left": ("to the top left side of the", "to the top left of the"),
    "top_right": ("to the top right side of the", "to the top right of the"),
    "bottom_left": ("to the bottom left side of the", "to the bottom left of the"),
    "bottom_right": ("to the bottom right side of the", "to the bottom right of the"),
}
SEPARATE_VERBS = ("separate the", "pull the", "move the", "push the")
SEPARATE_FROM = ("from the", "away from the", "apart from the")
SEPARATE_REST = ("rest of the blocks", "other blocks", "group")
POINT_VERBS = ("move your arm to the", "point at the", "go to the", "touch the")
TO = PREPOSITIONS


@functools.lru_cache(maxsize=256)
def ltdata_names(block: str) -> tuple[str, ...]:
    colour, shape = _split(block)
    return tuple(f"{colour} {w}" for w in SHAPE_WORDS[shape])


def ltdata_sentence(pick: Any, w: Wording) -> str:
    def name(b: str) -> str:
        return pick.choice(ltdata_names(b))

    f = w.family
    if f == "separate":
        rest = SEPARATE_REST + tuple(ltdata_names(w.avoid[0])) if w.avoid else SEPARATE_REST
        return f"{pick.choice(SEPARATE_VERBS)} {name(w.block)} {pick.choice(SEPARATE_FROM)} {pick.choice(rest)}"
    if f == "point2block":
        return f"{pick.choice(POINT_VERBS)} {name(w.block)}"
    verb, block = pick.choice(VERBS), name(w.block)
    if f == "block2block":
        return f"{verb} {block} {pick.choice(TO)} {name(w.other)}"
    if f == "block2absolutelocation":
        return f"{verb} {block} {pick.choice(TO)} {pick.choice(LOCATION_WORDS[w.where])}"
    if f == "block2relativelocation":
        return f"{verb} {block} {pick.choice(AMOUNT_WORDS[w.distance])}{pick.choice(DIRECTION_WORDS[w.where])}"
    if f == "block2blockrelativelocation":
        return f"{verb} {block} {pick.choice(SIDE_WORDS[w.where])} {name(w.other)}"
    raise LtdataError(f"unknown task family {f!r}")


GRAMMARS: dict[str, Callable[[Any, Wording], str]] = {"parity": parity_sentence, "ltdata": ltdata_sentence}
