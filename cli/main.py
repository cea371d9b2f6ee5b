"""The `ltdata` command: one subcommand per stage."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import console, user_errors
from .ingest import ingest_command

app = typer.Typer(
    name="ltdata",
    help="Raw robot teleoperation logs -> language-conditioned training data (Language-Table recipe).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.command("ingest")(ingest_command)


@app.command("demo")
@user_errors
def demo_command(
    out: Path = typer.Option(Path("demo_out"), "--out", "-o", help="Where the demo writes everything."),
    episodes: int = typer.Option(3, help="Synthetic episodes to generate."),
    duration: float = typer.Option(8.0, help="Seconds per episode."),
    workers: int = typer.Option(1, "--workers", "-j"),
) -> None:
    """End-to-end demo on built-in simulated data."""
    from ltdata.demo import run_demo

    run_demo(out, episodes=episodes, duration_s=duration, workers=workers, say=lambda s: console.print(s, highlight=False))


@app.command("pipelines")
def pipelines_command() -> None:
    """List the bundled pipeline definitions."""
    from ltdata.config import bundled_pipeline_dir, bundled_pipelines

    for name in bundled_pipelines():
        console.print(f"{name}  ({bundled_pipeline_dir() / (name + '.toml')})", highlight=False)


if __name__ == "__main__":  # pragma: no cover
    app()
