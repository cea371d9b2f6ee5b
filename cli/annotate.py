"""`ltdata annotate` and `ltdata view`: the local labeling app and the dataset viewer (docs/annotate.md)."""

from __future__ import annotations

from pathlib import Path

import typer

from ltdata.config import parse_set_option

from .common import console, user_errors


def _say(text: str) -> None:
    console.print(text, highlight=False, soft_wrap=True)


@user_errors
def annotate_command(
    store_dir: Path = typer.Argument(..., help="Store written by `ltdata ingest`."),
    annotator: str = typer.Option(..., "--annotator", help="Your name on the labels (letters, digits, . _ -)."),
    port: int = typer.Option(8770, "--port", help="Port on 127.0.0.1 (0 = any free one)."),
    set_: list[str] = typer.Option([], "--set", help="Override a pipeline value: annotate.key=value, labels.key=..."),
) -> None:
    """Label collect episodes in the browser: marks, commands, quota; every change saved as a native label file."""
    from ltdata.annotate.app import annotate_session, serve

    serve(annotate_session(store_dir, annotator, parse_set_option(set_)), port, _say)


@user_errors
def view_command(
    path: Path = typer.Argument(..., help="A store or a LeRobot v3.0 dataset."),
    port: int = typer.Option(8771, "--port", help="Port on 127.0.0.1 (0 = any free one)."),
) -> None:
    """Look at a store or dataset in the browser: frames with the action, state/action plots, sync decisions."""
    from ltdata.annotate.app import serve, view_session

    serve(view_session(path), port, _say)
