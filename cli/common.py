"""Shared CLI plumbing: error display, progress bars, reject summaries."""

from __future__ import annotations

import functools
import sys
from collections import Counter
from typing import Any, Callable

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from ltdata.errors import LtdataError
from ltdata.schema import Reject

console = Console(stderr=True)
out = Console()


def user_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Print LtdataErrors as one clear line (no traceback) and exit with status 2."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except LtdataError as exc:
            console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False)
            raise typer.Exit(2) from None

    return wrapper


def parse_list(text: str) -> list[str]:
    """A comma-separated option (e.g. task families) -> its non-empty, stripped items."""
    return [item.strip() for item in text.split(",") if item.strip()]


def parse_size(text: str, option: str) -> tuple[int, int]:
    """WIDTHxHEIGHT (the video convention, e.g. 320x180) -> (width, height); the one size syntax of every command."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise LtdataError(f"{option} {text!r}: write WIDTHxHEIGHT, e.g. 320x180") from None
    if w <= 0 or h <= 0:
        raise LtdataError(f"{option} {text!r}: width and height must be positive")
    return w, h


def progress_bar() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[extra]}"),
        TimeElapsedColumn(),
        console=console,
        transient=False,
        disable=not sys.stderr.isatty(),
    )


def print_rejects(rejects: list[Reject], limit: int = 8) -> None:
    if not rejects:
        return
    counts = Counter((r.stage, r.reason) for r in rejects)
    table = Table(title=f"{len(rejects)} reject(s) (full list in the store's rejects.jsonl)")
    for col in ("stage", "reason", "count"):
        table.add_column(col)
    for (stage, reason), n in sorted(counts.items()):
        table.add_row(stage, reason, str(n))
    console.print(table)
    for r in rejects[:limit]:
        console.print(f"  {escape(str(r))}", highlight=False, soft_wrap=True)
    if len(rejects) > limit:
        console.print(f"  ... and {len(rejects) - limit} more")
