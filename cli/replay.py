"""`ltdata replay`: apply a published dataset's actions in the simulator and compare with what was recorded."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from .common import console, out, print_table, user_errors


def _mm(v: float | None) -> str:
    return "-" if v is None else f"{1e3 * v:.3f}"


@user_errors
def replay_command(
    dataset: Path = typer.Argument(..., help="A LeRobot dataset published from `collect --sim --policy oracle`."),
    episodes: int | None = typer.Option(None, "--episodes", "-n", help="Replay the first N episodes (default: all)."),
    png: Path | None = typer.Option(Path("replay_worst.png"), "--png",
                                    help="Recorded vs replayed paths of the worst episode ('' for none)."),
    workers: int = typer.Option(1, "--workers", "-j", help="Episodes replayed in parallel processes."),
    as_json: bool = typer.Option(False, "--json", help="Print every episode and the summary as JSON."),
) -> None:
    """Reset the simulator to each episode's recorded scene, apply its actions at the dataset's control rate, and
    report per episode the max block/effector position error and whether the success verdict agrees."""
    from ltdata.extras import require_extra

    require_extra("pybullet", "sim", "ltdata replay")
    from ltdata.sim.replay import replay_dataset, replay_png

    if episodes is not None and episodes < 1:
        raise typer.BadParameter("must be at least 1", param_hint="--episodes")
    report = replay_dataset(dataset, episodes, workers)
    summary = report.summary()
    worst = report.worst()
    if png is not None and str(png) and worst is not None:
        summary["png"] = str(replay_png(worst, png))
    if as_json:
        out.print_json(json.dumps({"episodes": [e.row() for e in report.episodes], "summary": summary}))
        return
    table = Table(title=f"replay of {dataset} at {report.fps} Hz")
    for col in ("episode", "source", "steps", "block err mm", "effector err mm", "success rec/replay", "note"):
        table.add_column(col)
    for e in report.episodes:
        verdict = "-" if e.skipped else f"{e.recorded_success}/{e.replayed_success}"
        table.add_row(str(e.episode_index), e.source, str(e.steps), _mm(e.max_block_error_m),
                      _mm(e.max_effector_error_m), verdict,
                      e.skipped or ("" if e.agrees else "DISAGREES") or f"reset by {e.reset}")
    print_table(table)
    if summary["replayed"]:
        worst_png = f"; worst episode: {summary['png']}" if "png" in summary else ""
        console.print(f"replayed {summary['replayed']} of {summary['episodes']} episode(s): success agrees on "
                      f"{summary['success_agreement']:.1%}, median max block error "
                      f"{summary['median_max_block_error_mm']} mm, max {summary['max_block_error_mm']} mm{worst_png}",
                      highlight=False)
    else:
        console.print("no episode could be replayed (none starts at a recorded simulated scene)", highlight=False)
