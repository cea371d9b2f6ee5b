"""Long-horizon prompts shown to a collecting operator (the paper's play prompts): they guide play
and are kept in the episode's metadata, never used as labels."""

from __future__ import annotations

import numpy as np

PROMPTS = (
    "make a smiley face out of the blocks",
    "put all the blocks in a vertical line",
    "put all the blocks in a horizontal line",
    "sort the blocks by colour into the four corners",
    "group the blocks by colour",
    "make a square with the blocks",
    "put the blocks in a circle in the middle of the board",
    "make a diagonal line from the top left to the bottom right",
    "separate the blocks as far apart as possible",
    "push every block to the left side of the board",
    "stack the blocks of each colour next to each other",
    "make the shape of a letter L with the blocks",
)


def prompt_drawer(seed: int | None = None):
    """A function returning a random prompt, never the same one twice in a row."""
    rng = np.random.default_rng(seed)
    last = [-1]

    def draw() -> str:
        i = int(rng.integers(len(PROMPTS)))
        if i == last[0]:
            i = (i + 1) % len(PROMPTS)
        last[0] = i
        return PROMPTS[i]

    return draw
