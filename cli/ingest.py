"""`ltdata ingest`."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ltdata.config import Override, Pipeline, apply_overrides, gather_overrides, load_pipeline
from ltdata.errors import LtdataError
from ltdata.executor import Executor
from ltdata.extras import require_extra
from ltdata.stages.ingest import ingest

from .common import (
    bar_progress,
    build_executor,
    console,
    counts_text,
    executor_option,
    out,
    print_overrides,
    print_rejects,
    progress_bar,
    ray_address_option,
    user_errors,
    workers_option,
)


@user_errors
def ingest_command(
    raw_dir: Path = typer.Argument(
        ..., help="Raw episode directory (or a folder of them); with --from rlds, an RLDS dataset."),
    out_dir: Path = typer.Option(..., "--out", "-o", help="Store directory to write (created or updated)."),
    pipeline: str = typer.Option("language_table_real", "--pipeline", "-p",
                                 help="Bundled pipeline name or a .toml path."),
    camera_latency: str | None = typer.Option(None, help="Camera latency in seconds, or 'auto' to estimate it."),
    control_rate: float | None = typer.Option(None, help="Output control rate (Hz)."),
    frame_choice: str | None = typer.Option(None, help="latest | nearest frame per tick."),
    time_unit: str | None = typer.Option(None, help="Time unit of robot log and frame times: s|ms|us|ns|auto."),
    workers: int | None = workers_option("Episodes processed in parallel."),
    executor: str | None = executor_option(),
    ray_address: str | None = ray_address_option(),
    strict: bool = typer.Option(False, help="Fail at the first rejected episode (dropped ticks are data, not errors)."),
    strict_ticks: bool = typer.Option(False, help="Fail at the first reject of any kind, dropped ticks included."),
    qa: bool = typer.Option(True, help="Write a sync QA picture per episode."),
    set_: list[str] = typer.Option([], "--set", help="Override any pipeline value: section.key=value."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    source: str = typer.Option("raw", "--from",
                               help="raw: ltdata raw episodes | rlds: an RLDS (TFDS) dataset directory."),
) -> None:
    """Validate raw collect episodes and synchronize them into control-rate steps."""
    overrides = gather_overrides(set_, [
        Override("camera.latency", camera_latency, "--camera-latency"),
        Override("sync.control_rate_hz", control_rate, "--control-rate"),
        Override("sync.frame_choice", frame_choice, "--frame-choice"),
        Override("robot_log.time_unit", time_unit, "--time-unit"),
        Override("camera.time_unit", time_unit, "--time-unit"),
    ])
    pipe = apply_overrides(load_pipeline(pipeline), overrides)
    if source not in ("raw", "rlds"):
        raise LtdataError(f"--from {source!r}: choose raw or rlds")
    if source == "rlds":
        require_extra("tensorflow_datasets", "rlds", "ltdata ingest --from rlds")
    ex = build_executor(executor, ray_address, workers, pipe.executor)
    if source == "rlds":
        _ingest_rlds(raw_dir, out_dir, pipe, strict, as_json, overrides, ex)
        return
    with progress_bar() as bar:
        on_progress = bar_progress(bar, {"latency": "estimating latency", "sync": "syncing episodes"})
        report = ingest(raw_dir, out_dir, pipe, executor=ex, strict=strict,
                        strict_ticks=strict_ticks, qa_plots=qa, progress=on_progress)
    s = {**report.summary(), "latency": _latencies(report.latencies), "overrides": [o.to_dict() for o in overrides]}
    if as_json:
        out.print_json(json.dumps(s))
        return
    _print_summary(s, pipe)
    print_overrides(overrides)
    print_rejects(report.rejects)


def _print_summary(s: dict, pipe: Pipeline) -> None:
    """The run in a few lines: counts, then the latency of (at most 8) cameras, then every fallback."""
    units = ", ".join(f"{unit} ({n})" for unit, n in s["time_units"].items()) or "none"
    console.print(
        f"[green]ingested[/] {s['episodes']} episode(s), {s['steps']} steps at {pipe.sync.control_rate_hz:g} Hz, "
        f"{s['hours']:.3f} h -> {s['store']}  (resumed {s['resumed']}, rejected episodes {s['rejected_episodes']}, "
        f"latency: {counts_text(s['latency_methods'])}, time units: {units})", highlight=False, soft_wrap=True)
    shown = s["latency"][:8]
    if shown:
        more = f", ... and {len(s['latency']) - len(shown)} more" if len(s["latency"]) > len(shown) else ""
        console.print("camera latency: " + ", ".join(
            f"{r['episode_id']}/{r['camera']} {r['latency_ms']:g} ms"
            + (f" +- {r['stderr_ms']:g}" if r["stderr_ms"] is not None else "") + f" ({r['source']})"
            for r in shown) + more, highlight=False, soft_wrap=True)
    for r in (r for r in s["latency"] if r["source"] == "fallback"):
        console.print(f"[yellow]latency_fallback[/] {r['episode_id']}/{r['camera']}: {r['latency_ms']:g} ms, "
                      f"{r['why']}", highlight=False, soft_wrap=True)


def _latencies(chosen: list[dict]) -> list[dict]:
    """Camera latency per ingested episode and camera in ms, where it came from (configured, manifest,
    estimated, aggregate, fallback) and why."""
    def ms(v: float | None) -> float | None:
        return None if v is None else round(1e3 * v, 1)

    return [{"episode_id": r["episode_id"], "camera": r["camera"], "latency_ms": ms(r["latency_s"]),
             "source": r["method"], "stderr_ms": ms(r["stderr_s"]), "why": r["why"]} for r in chosen]


def _ingest_rlds(rlds_dir: Path, out_dir: Path, pipe: Pipeline, strict: bool, as_json: bool,
                 overrides: list[Override], executor: Executor) -> None:
    """`--from rlds`: import an RLDS dataset (frames as encoded-image sources, instructions as segments)."""
    from ltdata.stages.import_rlds import import_rlds

    with progress_bar() as bar:
        on_progress = bar_progress(bar, {"import": "importing RLDS episodes"})
        report = import_rlds(rlds_dir, out_dir, pipe, executor=executor, strict=strict,
                             progress=on_progress)
    s = {**report.summary(), "overrides": [o.to_dict() for o in overrides]}
    if as_json:
        out.print_json(json.dumps(s))
        return
    console.print(
        f"[green]imported[/] {s['episodes']} of {s['episodes_read']} RLDS episode(s), {s['steps']} steps at "
        f"{pipe.sync.control_rate_hz:g} Hz, {s['segments']} segment(s) -> {s['store']}  (resumed {s['resumed']}, "
        f"rejected episodes {s['rejected_episodes']}, unlabeled steps {s['unlabeled_steps']})",
        highlight=False, soft_wrap=True)
    print_overrides(overrides)
    print_rejects(report.rejects)
