"""`ltdata ingest`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from ltdata.config import Pipeline, apply_overrides, load_pipeline, parse_set_option
from ltdata.errors import LtdataError
from ltdata.executor import LocalExecutor
from ltdata.stages.ingest import ingest

from .common import console, out, print_rejects, progress_bar, user_errors


@user_errors
def ingest_command(
    raw_dir: Path = typer.Argument(..., help="Raw episode directory (or a folder of them); with --from rlds, an RLDS dataset."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="Store directory to write (created or updated)."),
    pipeline: str = typer.Option("language_table_real", "--pipeline", "-p", help="Bundled pipeline name or a .toml path."),
    camera_latency: Optional[str] = typer.Option(None, help="Camera latency in seconds, or 'auto' to estimate it."),
    control_rate: Optional[float] = typer.Option(None, help="Output control rate (Hz)."),
    frame_choice: Optional[str] = typer.Option(None, help="latest | nearest frame per tick."),
    time_unit: Optional[str] = typer.Option(None, help="Time unit of robot log and frame times: s|ms|us|ns|auto."),
    workers: int = typer.Option(1, "--workers", "-j", help="Episodes processed in parallel."),
    strict: bool = typer.Option(False, help="Fail at the first reject instead of reporting and going on."),
    qa: bool = typer.Option(True, help="Write a sync QA picture per episode."),
    set_: list[str] = typer.Option([], "--set", help="Override any pipeline value: section.key=value."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    source: str = typer.Option("raw", "--from", help="raw: ltdata raw episodes | rlds: an RLDS (TFDS) dataset directory."),
) -> None:
    """Validate raw collect episodes and synchronize them into control-rate steps."""
    overrides = parse_set_option(set_)
    overrides.update({
        "camera.latency": camera_latency,
        "sync.control_rate_hz": control_rate,
        "sync.frame_choice": frame_choice,
        "robot_log.time_unit": time_unit,
        "camera.time_unit": time_unit,
    })
    pipe = apply_overrides(load_pipeline(pipeline), overrides)
    if source == "rlds":
        _ingest_rlds(raw_dir, out_dir, pipe, strict, as_json)
        return
    if source != "raw":
        raise LtdataError(f"--from {source!r}: choose raw or rlds")
    with progress_bar() as bar:
        tasks: dict[str, int] = {}
        hours = [0.0]

        def on_progress(phase: str, n: int, h: float) -> None:
            if phase not in tasks:
                label = "estimating latency" if phase == "latency" else "syncing episodes"
                tasks[phase] = bar.add_task(label, total=None, extra="")
            hours[0] += h
            bar.update(tasks[phase], advance=n, extra=f"{hours[0]:.2f} h" if phase == "sync" else "")

        report = ingest(raw_dir, out_dir, pipe, executor=LocalExecutor(workers), strict=strict, qa_plots=qa, progress=on_progress)
    if as_json:
        out.print_json(json.dumps(report.summary()))
    else:
        s = report.summary()
        console.print(
            f"[green]ingested[/] {s['episodes']} episode(s), {s['steps']} steps at {pipe.sync.control_rate_hz:g} Hz, "
            f"{s['hours']:.3f} h -> {s['store']}  (resumed {s['resumed']}, rejected episodes {s['rejected_episodes']}, "
            f"latency: {s['latency_methods']}, time units: {s['time_units']})"
        )
        print_rejects(report.rejects)


def _ingest_rlds(rlds_dir: Path, out_dir: Path, pipe: Pipeline, strict: bool, as_json: bool) -> None:
    """`--from rlds`: import an RLDS dataset (frames as encoded-image sources, instructions as segments)."""
    from ltdata.stages.import_rlds import import_rlds

    with progress_bar() as bar:
        task = bar.add_task("importing RLDS episodes", total=None, extra="")

        def on_progress(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        report = import_rlds(rlds_dir, out_dir, pipe, strict=strict, progress=on_progress)
    s = report.summary()
    if as_json:
        out.print_json(json.dumps(s))
        return
    console.print(
        f"[green]imported[/] {s['episodes']} of {s['episodes_read']} RLDS episode(s), {s['steps']} steps at "
        f"{pipe.sync.control_rate_hz:g} Hz, {s['segments']} segment(s) -> {s['store']}  (resumed {s['resumed']}, "
        f"rejected episodes {s['rejected_episodes']}, unlabeled steps {s['unlabeled_steps']})"
    )
    print_rejects(report.rejects)
