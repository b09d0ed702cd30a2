"""`geomola plot RUN`: a run's training curves (metrics.jsonl) as PNGs, optionally mirrored to TensorBoard."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer

from geomola.cli.console import console


def plot(
    run: Path = typer.Argument(..., help="run folder (pretrain or policy), or one metrics.jsonl"),
    out: Path = typer.Option(None, "--out", help="folder for the PNGs (default: RUN/plots)"),
    log: Literal["tensorboard"] = typer.Option(
        None, "--log", help="tensorboard: also write TensorBoard event files beside each metrics.jsonl"
    ),
) -> None:
    """Draw losses per branch, learning rate, codebook perplexity, utilisation and dead codes per step.
    Example: geomola plot runs/pretrain --log tensorboard"""
    from geomola.eval.curves import plot_run, write_tensorboard

    for path in plot_run(run, out):
        console.print(f"wrote {path}")
    if log == "tensorboard":
        for folder in write_tensorboard(run):
            console.print(f"wrote {folder} (tensorboard --logdir {folder.parent})")


def register(app: typer.Typer) -> None:
    """Attach `geomola plot` to the app."""
    app.command("plot")(plot)
