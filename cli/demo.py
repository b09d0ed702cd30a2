"""`geomola demo [DIR] [--quick]`: record, convert, pretrain, train the policy, inspect, evaluate, roll out."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from geomola.cli.console import console
from geomola.cli.options import Threads, apply_threads


def summary_table(result) -> Table:
    """Where every stage's output is and its headline figure."""
    table = Table(
        title=f"geomola demo{' --quick' if result.quick else ''}: {result.seconds / 60:.1f} min in {result.out}"
    )
    for col in ("stage", "output", "figure", "time"):
        table.add_column(col, justify="right" if col == "time" else "left")
    for s in result.stages:
        table.add_row(s.name, s.output, s.figure, f"{s.seconds:.0f} s")
    return table


def demo(
    out: Annotated[Path, typer.Argument(help="folder for every stage's output")] = Path("geomola-demo"),
    quick: Annotated[bool, typer.Option("--quick", help="CI size: a ~2-minute smoke run of the whole chain")] = False,
    seed: Annotated[int, typer.Option(help="seed of the recorded demos and of training")] = 0,
    overwrite: Annotated[bool, typer.Option(help="replace an earlier demo in DIR")] = False,
    threads: Threads = None,
) -> None:
    """The whole chain on a CPU in one command, on scripted ALOHA sim demos. Example: geomola demo --quick"""
    from geomola.demo import run_demo

    threads = apply_threads(threads)
    result = run_demo(
        out,
        quick=quick,
        seed=seed,
        overwrite=overwrite,
        log=console.print,
        threads=threads,
        show_progress=console.is_terminal,
        on_stage=lambda s: console.print(f"  [green]done[/] {s.name} in {s.seconds:.0f} s: {s.figure}"),
    )
    console.print(summary_table(result))
    console.print(f"summary: {Path(result.out) / 'summary.json'}")


def register(app: typer.Typer) -> None:
    """Attach `geomola demo` to the app."""
    app.command("demo")(demo)
