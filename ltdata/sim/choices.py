"""Random choices that can be sampled or exhausted.

An instruction grammar is written once as a function of a chooser (`.choice(options)`): given a
`Picker` it samples one sentence, and `exhaust` enumerates every sentence it can produce by
walking all branches of its choices. Standard library only: `benchmarks/_sim_parity_public.py`
loads this file by path to exhaust the public env's samplers the same way.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any


class Picker:
    """`.choice` with a numpy Generator: each option equally likely."""

    def __init__(self, rng: Any):
        self.rng = rng

    def choice(self, options: Sequence[Any], *args: Any, **kwargs: Any) -> Any:
        options = list(options)
        return options[int(self.rng.integers(len(options)))]


class Scripted:
    """A chooser that takes the given branch at each choice (the first branch past the script)."""

    def __init__(self, path: list[int]):
        self.path = path
        self.sizes: list[int] = []
        self.taken: list[int] = []

    def choice(self, options: Sequence[Any], *args: Any, **kwargs: Any) -> Any:
        options = list(options)
        k = len(self.taken)
        i = self.path[k] if k < len(self.path) else 0
        self.sizes.append(len(options))
        self.taken.append(i)
        return options[i]


def exhaust(call: Callable[[Scripted], Any]) -> set[str]:
    """Every result of `call(chooser)` over all branches of its choices (depth first)."""
    out: set[str] = set()
    stack: list[list[int]] = [[]]
    while stack:
        chooser = Scripted(stack.pop())
        out.add(str(call(chooser)))
        for k in range(len(chooser.path), len(chooser.sizes)):
            stack += [chooser.taken[:k] + [alt] for alt in range(1, chooser.sizes[k])]
    return out
