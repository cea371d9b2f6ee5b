"""Shared CLI plumbing: error display, progress bars, reject summaries, the executor options."""

from __future__ import annotations

import errno
import functools
import sys
from collections import Counter
from collections.abc import Callable
from typing import Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.measure import Measurement
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from ltdata.config import ExecutorConfig, Override, describe_overrides
from ltdata.errors import EXIT_FAILURE, LtdataError, UsageError
from ltdata.executor import EXECUTORS, Executor, make_executor
from ltdata.extras import require_extra
from ltdata.progress import ProgressEvent
from ltdata.schema import Reject
from ltdata.store import REJECTS_FILE

# soft wrap by default: a message or path is never broken at the terminal width (it reads and greps whole)
console = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)


_OS_REASONS = {
    errno.ENOSPC: "no space left on the device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "the file system is read-only",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.ENOTDIR: "a path component is a file, not a directory",
    errno.EISDIR: "is a directory where a file was expected",
    errno.EEXIST: "already exists",
}


def error_line(message: str) -> None:
    """One clear line on stderr, never wrapped (soft wrap) so it reads and greps whole at any width."""
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)


def user_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """LtdataErrors and OS write failures as one line (no traceback), exiting with the error's code.

    Exit codes: 0 ok, 1 failure (output not writable, `--strict` met a reject), 2 usage, 3 input rejected.
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except LtdataError as exc:
            error_line(str(exc))
            raise typer.Exit(exc.exit_code) from None
        except OSError as exc:
            reason = _OS_REASONS.get(exc.errno or -1)
            if reason is None:
                raise
            where = exc.filename or ""
            error_line(f"{where}: {reason} ({exc.strerror})" if where else f"{reason} ({exc.strerror})")
            raise typer.Exit(EXIT_FAILURE) from None

    return wrapper


def executor_option() -> Any:
    """`--executor local|ray` of every batch command (docs/scale.md)."""
    return typer.Option(None, "--executor", help="Where episodes run: local (this machine's processes) | ray "
                        "(a Ray cluster; pip extra [ray]). Default: the pipeline's [executor], else local.")


def ray_address_option() -> Any:
    """`--ray-address ADDR` of every batch command."""
    return typer.Option(None, "--ray-address", help="With --executor ray: auto (the running cluster), local "
                        "(start one here) or a cluster address. Default: a running cluster, else start one here.")


def workers_option(what: str) -> Any:
    """`--workers/-j N`: local worker processes, or the CPUs of a Ray instance started here."""
    return typer.Option(None, "--workers", "-j", help=f"{what} (default 1; with --executor ray: the CPUs of a "
                        "Ray instance started here, default all).")


def build_executor(kind: str | None, ray_address: str | None, workers: int | None,
                   configured: ExecutorConfig | None = None) -> Executor:
    """The executor of a command: its flags first, then the pipeline's [executor] section, then local
    with one worker. Ray missing is one line naming the extra (`RayExecutor`)."""
    cfg = configured or ExecutorConfig()
    chosen = kind or cfg.kind
    if chosen not in EXECUTORS:
        raise UsageError(f"--executor {chosen!r}: choose {' or '.join(EXECUTORS)}")
    if ray_address and chosen != "ray":
        raise UsageError("--ray-address only applies with --executor ray")
    if workers is not None and workers < 1:
        raise UsageError(f"--workers {workers}: must be at least 1")
    return make_executor(chosen, workers if workers is not None else (cfg.workers or None),
                         ray_address or cfg.ray_address or None)


def print_overrides(overrides: list[Override]) -> None:
    """Echo the overrides a run used (flags and --set), so a summary shows what changed from the pipeline."""
    if overrides:
        console.print(f"overrides: {describe_overrides(overrides)}", highlight=False, soft_wrap=True)


def counts_text(counts: dict[str, int]) -> str:
    """{'estimated': 1, 'aggregate': 2} -> '1 estimated, 2 aggregate' (no dict reprs in summaries)."""
    return ", ".join(f"{n} {k}" for k, n in counts.items()) or "none"


def require_policy_extras(command: str, policy: str, robots: list[str]) -> None:
    """A checkpoint policy needs torch, a simulated robot pybullet: say so (with the pip line) before any work."""
    if policy not in ("random", "oracle", "teleop"):
        require_extra("torch", "train", f"{command} --policy CHECKPOINT")
    if any(r.rpartition("=")[2] == "sim" for r in robots):
        require_extra("pybullet", "sim", f"{command} with a simulated robot")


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


def bar_progress(bar: Progress, labels: dict[str, str]) -> Callable[[ProgressEvent], None]:
    """A stage's progress callback drawn on `bar`: one task per phase (`labels` names them), counted
    by `advance` or placed at `done` of `total`; phases that carry data hours show their sum."""
    tasks: dict[str, Any] = {}
    hours: Counter[str] = Counter()

    def on_event(event: ProgressEvent) -> None:
        if event.phase not in tasks:
            tasks[event.phase] = bar.add_task(labels.get(event.phase, event.phase), total=event.total, extra="")
        hours[event.phase] += event.hours
        extra = f"{hours[event.phase]:.2f} h" if hours[event.phase] else ""
        if event.done is not None:
            bar.update(tasks[event.phase], completed=event.done, total=event.total, extra=extra)
        else:
            bar.update(tasks[event.phase], advance=event.advance, extra=extra)

    return on_event


def print_table(table: Table, to: Console = out) -> None:
    """A table at its natural width, never squeezed into a narrow terminal: a cell split over lines reads
    (and greps) badly; a terminal narrower than the table soft-wraps its lines instead."""
    natural = Measurement.get(to, to.options.update(max_width=10_000), table).maximum
    if natural <= to.width:
        to.print(table)
        return
    wide = Console(file=to.file, width=natural, color_system=to.color_system, force_terminal=to.is_terminal)
    wide.print(table)


def print_rejects(rejects: list[Reject], limit: int = 8) -> None:
    if not rejects:
        return
    counts = Counter((r.stage, r.reason) for r in rejects)
    table = Table(title=f"{len(rejects)} reject(s) (full list in the store's {REJECTS_FILE})")
    for col in ("stage", "reason", "count"):
        table.add_column(col)
    for (stage, reason), n in sorted(counts.items()):
        table.add_row(stage, reason, str(n))
    print_table(table, console)
    for r in rejects[:limit]:
        console.print(f"  {escape(str(r))}", highlight=False, soft_wrap=True)
    if len(rejects) > limit:
        console.print(f"  ... and {len(rejects) - limit} more")
