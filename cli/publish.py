"""`ltdata publish`, `ltdata validate`, `ltdata merge`."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ltdata.config import Override, apply_overrides, gather_overrides, load_pipeline
from ltdata.errors import EXIT_FAILURE
from ltdata.extras import require_extra

from .common import (
    bar_progress,
    build_executor,
    console,
    counts_text,
    executor_option,
    out,
    parse_size,
    print_overrides,
    print_rejects,
    progress_bar,
    ray_address_option,
    user_errors,
    workers_option,
)


def _pipeline_of(store: Path, pipeline: str | None):
    """The pipeline the store was ingested with, unless one is named."""
    from ltdata.config import parse_pipeline
    from ltdata.store import Store

    if pipeline:
        return load_pipeline(pipeline)
    opened = Store.open(store)
    return parse_pipeline(opened.info().pipeline, where=f"{opened.info_path} pipeline")


@user_errors
def publish_command(
    store: Path = typer.Argument(..., help="ltdata store (from `ltdata ingest`, with segments from relabel-join)."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="Dataset folder to write."),
    fmt: str = typer.Option("lerobot", "--format", "-f", help="Output format."),
    format_variant: str | None = typer.Option(
        None, help="rlds: tfrecord (default) | array_record (TensorFlow-free readers)."),
    layout: str | None = typer.Option(
        None, help="segments (one episode per labeled demo) | collect (one per synced run)."),
    pipeline: str | None = typer.Option(None, "--pipeline", "-p", help="Pipeline name/.toml (default: the store's)."),
    codec: str | None = typer.Option(None, help="libsvtav1 | h264 | hevc."),
    crf: int | None = typer.Option(None),
    gop: int | None = typer.Option(None, "--g", help="Keyframe interval (GOP size)."),
    preset: str | None = typer.Option(None),
    image_size: str | None = typer.Option(None, help="WIDTHxHEIGHT of published frames (default: pipeline output)."),
    validation_share: float | None = typer.Option(None, help="Share of collect episodes in the validation split."),
    append: bool = typer.Option(False, help="Add the store's new episodes to an existing dataset."),
    workers: int | None = workers_option("Store episodes decoded/encoded in parallel."),
    executor: str | None = executor_option(),
    ray_address: str | None = ray_address_option(),
    strict: bool = typer.Option(False, help="Fail at the first reject."),
    set_: list[str] = typer.Option([], "--set", help="Override any pipeline value: section.key=value."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Publish the store as a training dataset (LeRobot v3.0)."""
    if fmt == "rlds":
        require_extra("tensorflow_datasets", "rlds", "ltdata publish --format rlds")
    from ltdata.stages.publish import publish

    w, h = parse_size(image_size, "--image-size") if image_size else (None, None)
    overrides = gather_overrides(set_, [
        Override("publish.image_width", w, "--image-size"), Override("publish.image_height", h, "--image-size"),
        Override("publish.layout", layout, "--layout"), Override("publish.codec", codec, "--codec"),
        Override("publish.crf", crf, "--crf"), Override("publish.g", gop, "--g"),
        Override("publish.preset", preset, "--preset"),
        Override("publish.validation_share", validation_share, "--validation-share"),
        Override("rlds.variant", format_variant, "--format-variant"),
    ])
    pipe = apply_overrides(_pipeline_of(store, pipeline), overrides)
    ex = build_executor(executor, ray_address, workers, pipe.executor)
    with progress_bar() as bar:
        on_progress = bar_progress(bar, {"publish": "publishing store episodes"})
        report = publish(store, out_dir, pipe, fmt=fmt, append=append, executor=ex,
                         strict=strict, progress=on_progress)
    s = {**report.summary(), "overrides": [o.to_dict() for o in overrides]}
    if as_json:
        out.print_json(json.dumps(s))
    elif report.up_to_date:
        console.print(f"[green]up to date[/] {s['out']}: {s['episodes']} episode(s), {s['frames']} frames")
    else:
        console.print(
            f"[green]published[/] {s['episodes']} episode(s) ({s['new_episodes']} new), {s['frames']} frames, "
            f"{s['tasks']} task(s), splits {counts_text(s['splits'])} -> {s['out']}  (layout {s['layout']}, "
            f"resumed {s['resumed_sources']} store episode(s))", highlight=False, soft_wrap=True
        )
    if not as_json:
        print_overrides(overrides)
        for warning in report.warnings:
            console.print(f"[yellow]warning[/] {warning}", highlight=False)
    print_rejects(report.rejects)


@user_errors
def validate_command(
    dataset: Path = typer.Argument(..., help="A LeRobot v3.0 dataset folder."),
    decode: bool = typer.Option(False, help="Also decode each episode's first and last frame."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Check a LeRobot v3.0 dataset for the known load-time failures; exit 1 on violations."""
    from ltdata.formats.lerobot import validate

    problems = validate(dataset, decode=decode)
    if as_json:
        out.print_json(json.dumps([{"check": p.check, "where": p.where, "message": p.message} for p in problems]))
    elif not problems:
        console.print(f"[green]ok[/] {dataset}: no violations", highlight=False, soft_wrap=True)
    else:
        console.print(f"[bold red]{len(problems)} violation(s)[/] in {dataset}:", highlight=False, soft_wrap=True)
        for p in problems[:50]:
            console.print(f"  {p}", highlight=False, soft_wrap=True)
        if len(problems) > 50:
            console.print(f"  ... and {len(problems) - 50} more")
    if problems:  # exit 1 like a failure, told apart from a crash by this last line
        checks = ", ".join(sorted({p.check for p in problems}))
        console.print(f"invalid: {dataset} fails {len(problems)} check(s) ({checks})", highlight=False, soft_wrap=True)
        raise typer.Exit(EXIT_FAILURE)


@user_errors
def merge_command(
    datasets: list[Path] = typer.Argument(..., help="Two or more LeRobot v3.0 datasets with the same features."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="New dataset folder."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Merge LeRobot v3.0 datasets (same features and fps) into a new one."""
    from ltdata.stages.publish import merge_datasets

    s = merge_datasets([Path(d) for d in datasets], out_dir)
    if as_json:
        out.print_json(json.dumps({**s, "datasets": [str(d) for d in datasets], "out": str(out_dir)}))
        return
    console.print(f"[green]merged[/] {len(datasets)} datasets: {s['episodes']} episodes, {s['frames']} frames, "
                  f"{s['tasks']} tasks -> {out_dir}")
