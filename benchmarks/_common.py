"""Small shared helpers for the benchmark scripts: timing, tables, the final JSON line."""

from __future__ import annotations

import json
import time
from contextlib import contextmanager
from typing import Any, Iterator


@contextmanager
def timed(into: dict[str, float], key: str) -> Iterator[None]:
    t = time.perf_counter()
    yield
    into[key] = time.perf_counter() - t


def print_table(title: str, rows: list[tuple[Any, ...]], header: tuple[str, ...]) -> None:
    cells = [tuple(str(c) for c in header)] + [tuple(str(c) for c in r) for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(header))]
    print(f"\n{title}")
    for i, row in enumerate(cells):
        print("  " + "  ".join(c.ljust(w) for c, w in zip(row, widths)))
        if i == 0:
            print("  " + "  ".join("-" * w for w in widths))


def summary_line(bench: str, *, target: Any, met: bool, **figures: Any) -> None:
    """The one JSON line every benchmark ends with: its figures, its target and whether it was met."""
    print(json.dumps({"bench": bench, **figures, "target": target, "met": bool(met)}))
