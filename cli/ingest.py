"""`ltdata ingest`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from ltdata.config import apply_overrides, load_pipeline, parse_set_option
from ltdata.executor import LocalExecutor
from ltdata.stages.ingest import ingest

from .common import console, out, print_rejects, progress_bar, user_errors


@user_errors
def ingest_command(
    raw_dir: Path = typer.Argument(..., help="Raw episode directory (or a folder of them)."),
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
            f"latency: {s['latency_methods']})"
        )
        print_rejects(report.rejects)
