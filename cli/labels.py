"""`ltdata relabel-join`, `ltdata stats` and `ltdata labels export-tasks`."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import typer

from ltdata.config import Override, apply_overrides, gather_overrides, parse_pipeline
from ltdata.errors import InputError, UsageError
from ltdata.store import Store

from .common import (
    bar_progress,
    console,
    out,
    print_overrides,
    print_rejects,
    print_table,
    progress_bar,
    user_errors,
)

labels_app = typer.Typer(help="Annotation tools: export tasks to label, import their exports.", no_args_is_help=True)


@user_errors
def relabel_join_command(
    store_dir: Path = typer.Argument(..., help="Store written by `ltdata ingest`."),
    label_files: list[Path] = typer.Argument(
        ..., help="Label files: .csv/.jsonl/.parquet (native) or .json (Label Studio export)."),
    time_unit: str | None = typer.Option(None, help="Unit of plain start/end columns: s (video seconds) or frame."),
    clip_tolerance: float | None = typer.Option(None, help="Seconds a label may overhang the synced steps or video."),
    min_steps: int | None = typer.Option(None, help="Full control steps a demonstration needs."),
    gap_policy: str | None = typer.Option(None, help="A label spanning a run gap: split | reject."),
    nfkc: bool | None = typer.Option(None, "--nfkc/--no-nfkc", help="Unicode NFKC before cleaning."),
    lowercase: bool | None = typer.Option(None, "--lowercase/--no-lowercase", help="Lowercase instructions."),
    replace: bool = typer.Option(False, help="Rebuild from these files only (forget earlier batches)."),
    strict: bool = typer.Option(False, help="Fail at the first reject instead of reporting and going on."),
    set_: list[str] = typer.Option([], "--set", help="Override a pipeline value: labels.key=value."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Map hindsight labels onto synced steps: the store's segments table (incremental)."""
    from ltdata.stages.relabel_join import relabel_join

    store = Store.open(store_dir)
    overrides = gather_overrides(set_, [
        Override("labels.time_unit", time_unit, "--time-unit"),
        Override("labels.clip_tolerance_s", clip_tolerance, "--clip-tolerance"),
        Override("labels.min_steps", min_steps, "--min-steps"),
        Override("labels.gap_policy", gap_policy, "--gap-policy"),
        Override("labels.nfkc", nfkc, "--nfkc"), Override("labels.lowercase", lowercase, "--lowercase"),
    ])
    elsewhere = [o.key for o in overrides if not o.key.startswith("labels.")]
    if elsewhere:
        raise UsageError(f"--set {', '.join(elsewhere)}: relabel-join reads only labels.* settings")
    pipe = apply_overrides(parse_pipeline(store.info().pipeline, where=str(store.info_path)), overrides)
    config = pipe.labels
    with progress_bar() as bar:
        on_progress = bar_progress(bar, {"read": "reading label files", "index": "indexing episode timelines"})
        report = relabel_join(store_dir, list(label_files), pipe, strict=strict, replace=replace, progress=on_progress)
    s = report.summary()
    if as_json:
        out.print_json(json.dumps({**s, "labels_config": dataclasses.asdict(config),
                                   "overrides": [o.to_dict() for o in overrides]}))
        _fail_if_nothing_was_read(label_files, report.rejects)
        return
    console.print(
        f"[green]joined[/] {s['labels_read']} label(s) from {s['files'] - s['files_skipped']} new/changed file(s) "
        f"({s['files_skipped']} unchanged) -> {s['segments']} segment(s) in {report.segments_path}  "
        f"(merged duplicates {s['merged_duplicates']}, split at gaps {s['split_labels']}, rejects {s['rejects']})",
        highlight=False, soft_wrap=True,
    )
    print_overrides(overrides)
    print_rejects(report.rejects)
    _fail_if_nothing_was_read(label_files, report.rejects)


def _fail_if_nothing_was_read(label_files: list[Path], rejects: list) -> None:
    """Exit 3 when every label file named on this command line was missing: the run joined nothing."""
    from ltdata.schema import Reason

    named = {str(Path(f).resolve()) for f in label_files}
    missing = {r.file for r in rejects if r.reason == Reason.MISSING_FILE.value and r.file in named}
    if missing == named:
        raise InputError(f"no label file could be read: {', '.join(sorted(missing))} not found")


@user_errors
def stats_command(
    store_dir: Path = typer.Argument(..., help="Store directory."),
    png: Path | None = typer.Option(None, help="Histogram picture (default STORE/stats.png)."),
    as_json: bool = typer.Option(False, "--json", help="Print the numbers as JSON."),
) -> None:
    """The paper's data table for this store, plus per-annotator counts and length histograms."""
    from rich.table import Table

    from ltdata.stats import compute_stats, stats_png

    store = Store.open(store_dir)
    stats = compute_stats(store)
    picture = stats_png(store, png or store.root / "stats.png")
    if as_json:
        out.print_json(json.dumps({**stats.to_dict(), "png": str(picture)}))
        return
    table = Table(title=f"data table: {store.root}")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for k, v in stats.rows():
        table.add_row(k, v)
    print_table(table)
    if stats.per_annotator:
        per = Table(title="demonstrations per annotator")
        per.add_column("annotator")
        per.add_column("demonstrations", justify="right")
        for k, v in stats.per_annotator.items():
            per.add_row(k, f"{v:,}")
        print_table(per)
    console.print(f"histograms: {picture}", highlight=False)


@labels_app.command("export-tasks")
@user_errors
def export_tasks_command(
    store_dir: Path = typer.Argument(..., help="Store directory."),
    out_file: Path = typer.Option(Path("label_studio_tasks.json"), "--out", "-o",
                                  help="Tasks JSON to import into Label Studio."),
    fmt: str = typer.Option("label-studio", "--format", help="Annotation tool (label-studio)."),
    url_prefix: str = typer.Option("", help="Prefix of each video URL, e.g. '/data/local-files/?d='."),
    relative_to: Path | None = typer.Option(None, help="Write video paths relative to this folder."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """One annotation task per collect episode (its primary video) plus the labeling config."""
    from ltdata.errors import LtdataError
    from ltdata.labels.label_studio import export_tasks

    if fmt != "label-studio":
        raise LtdataError(f"--format {fmt!r}: only label-studio is supported")
    res = export_tasks(Store.open(store_dir), out_file, url_prefix=url_prefix, relative_to=relative_to)
    if as_json:
        out.print_json(json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in res.items()}))
        return
    console.print(f"[green]wrote[/] {res['tasks']} task(s) -> {res['out']}; labeling config "
                  f"(frameRate {res['fps']:g}) -> {res['label_config']}", highlight=False)
