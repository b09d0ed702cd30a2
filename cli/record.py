"""`geomola record aloha-sim`: scripted ALOHA demonstrations in MuJoCo, written as ALOHA HDF5 files."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from geomola.cli.options import SimTask, parse_size
from geomola.errors import GeomolaError

app = typer.Typer(help="Record demonstrations.", no_args_is_help=True)


@app.callback()
def _group() -> None:
    """Record demonstrations (a group, so that `aloha-sim` stays a sub-command)."""


@app.command("aloha-sim")
def record_aloha_sim(
    out: Annotated[Path, typer.Argument(help="output folder (episode_N.hdf5, calibration.json, instructions.json)")],
    task: Annotated[SimTask, typer.Option(help="transfer-cube or insertion")] = "transfer-cube",
    episodes: Annotated[int, typer.Option(help="episodes to attempt (seeds seed, seed+1, ...)")] = 10,
    seed: Annotated[int, typer.Option(help="seed of the first episode's object poses")] = 0,
    camera: Annotated[str, typer.Option(help="MuJoCo camera to render")] = "top",
    size: Annotated[str, typer.Option(help="image size HxW")] = "240x320",
    fps: Annotated[
        int, typer.Option(help="recorded frame rate; divides the 50 Hz control rate (25 = every 2nd step)")
    ] = 25,
    keep_failures: Annotated[bool, typer.Option(help="also write episodes that did not reach reward 4")] = False,
) -> None:
    """Record scripted bimanual demonstrations of a gym-aloha end-effector task and print the success rate."""
    console = Console()
    try:
        from geomola.sim.recorder import record

        height, width = parse_size(size, "--size")
        with Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("ok {task.fields[ok]}"),
            TimeRemainingColumn(),
            console=console,
            disable=not console.is_terminal,
        ) as progress:
            bar = progress.add_task(f"recording {task}", total=episodes, ok=0)
            n_ok = 0

            def tick(result) -> None:
                nonlocal n_ok
                n_ok += int(result.success)
                progress.update(bar, advance=1, ok=n_ok)

            summary = record(
                out,
                task=task,
                episodes=episodes,
                seed=seed,
                camera=camera,
                height=height,
                width=width,
                fps=fps,
                keep_failures=keep_failures,
                on_episode=tick,
            )
    except GeomolaError as exc:
        console.print(f"[red]error:[/red] {exc}")
        raise typer.Exit(1) from None
    n = len(summary.results)
    per_ep = summary.seconds / max(1, n)
    console.print(
        f"scripted success {sum(r.success for r in summary.results)}/{n} = {summary.success_rate:.0%}; "
        f"{len(summary.written)} episodes written to {summary.out} ({per_ep:.1f} s per episode)"
    )
    stages = ", ".join(f"{k}: {v}" for k, v in summary.stages.items() if v)
    console.print(f"best reward stage per episode (0-4): {stages}")


def register(main_app: typer.Typer) -> None:
    """Mount `geomola record ...` on the main app."""
    main_app.add_typer(app, name="record")
