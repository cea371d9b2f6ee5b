"""The `ltdata` command: one subcommand per stage."""

from __future__ import annotations

from pathlib import Path

import typer

from .annotate import annotate_command, view_command
from .collect import COLLECT_CONTEXT, CollectCommand, collect_command
from .common import console, out, user_errors
from .eval import eval_command
from .ingest import ingest_command
from .labels import labels_app, relabel_join_command, stats_command
from .publish import merge_command, publish_command, validate_command
from .replay import replay_command
from .run import run_command
from .train import train_command

app = typer.Typer(
    name="ltdata",
    help="Raw robot teleoperation logs -> language-conditioned training data (Language-Table recipe).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # Click's plain help: Rich's panels cut option names short on narrow terminals
)


def _print_version(value: bool) -> None:
    if value:
        from ltdata import __version__

        out.print(f"ltdata {__version__}", highlight=False)
        raise typer.Exit(0)


@app.callback()
def main_options(
    version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                 help="Print the ltdata version and exit."),
) -> None:
    """Raw robot teleoperation logs -> language-conditioned training data (Language-Table recipe)."""


app.command("ingest")(ingest_command)
app.command("train")(train_command)
app.command("eval")(eval_command)
app.command("publish")(publish_command)
app.command("validate")(validate_command)
app.command("merge")(merge_command)
app.command("relabel-join")(relabel_join_command)
app.command("stats")(stats_command)
app.command("run")(run_command)
app.command("collect", cls=CollectCommand, context_settings=COLLECT_CONTEXT)(collect_command)
app.command("replay")(replay_command)
app.add_typer(labels_app, name="labels")
app.command("annotate")(annotate_command)
app.command("view")(view_command)


@app.command("demo")
@user_errors
def demo_command(
    out: Path = typer.Option(Path("demo_out"), "--out", "-o", help="Where the demo writes everything."),
    minutes: float = typer.Option(1.0, help="Simulated minutes of play to collect."),
    episode_minutes: float = typer.Option(0.5, help="Longest collect episode (minutes)."),
    train_steps: int = typer.Option(15, help="Optimizer steps of the short training run."),
    workers: int = typer.Option(2, "--workers", "-j"),
) -> None:
    """End-to-end demo on built-in simulated data: collect, ingest, relabel, publish, train, eval."""
    from ltdata.demo import run_demo

    run_demo(out, minutes=minutes, episode_minutes=episode_minutes, train_steps=train_steps, workers=workers,
             say=lambda s: console.print(s, highlight=False, soft_wrap=True))


@app.command("pipelines")
def pipelines_command() -> None:
    """List the bundled pipeline definitions."""
    from ltdata.config import bundled_pipeline_dir, bundled_pipelines

    for name in bundled_pipelines():
        out.print(f"{name}  ({bundled_pipeline_dir() / (name + '.toml')})", highlight=False, soft_wrap=True)


if __name__ == "__main__":  # pragma: no cover
    app()
