"""`geomola info`, `geomola validate` and `geomola preview`: look at a converted dataset."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from geomola.cli.console import console


def info(
    data: Path = typer.Argument(..., help="a converted dataset folder"),
    as_json: bool = typer.Option(False, "--json", help="print machine-readable JSON instead of tables"),
) -> None:
    """What a dataset holds. Example: geomola info out/open_drawer"""
    from geomola.data.dataset import open_dataset
    from geomola.data.summary import dataset_summary

    summary = dataset_summary(open_dataset(data))
    if as_json:
        typer.echo(json.dumps(summary, indent=2))
        return
    cams = ", ".join(f"{c['name']} {c['height']}x{c['width']}{_stored(c)}" for c in summary["cameras"])
    console.print(
        f"[bold]{summary['path']}[/]  source {summary['source']}, {summary['episodes']} episodes, {summary['frames']} frames "
        f"at {summary['fps']:g} fps, {summary['n_arms']} arm(s), cameras {cams}, keyposes {summary['keypose_method']['name']}, "
        f"{summary['shards']} shard(s), {summary['size_bytes'] / 1e6:.1f} MB"
    )
    table = Table(title="tasks")
    for col in ("task", "episodes", "frames", "keyposes/ep", "instructions"):
        table.add_column(col, justify="right" if col in ("episodes", "frames", "keyposes/ep") else "left")
    for name, t in summary["tasks"].items():
        instr = "; ".join(t["instructions"][:3]) + (
            f" (+{len(t['instructions']) - 3})" if len(t["instructions"]) > 3 else ""
        )
        table.add_row(name, str(t["episodes"]), str(t["frames"]), f"{t['keyposes_per_episode']:.1f}", instr)
    console.print(table)
    for s in summary["skipped"]:
        console.print(f"[yellow]skipped at conversion[/] {s['path']}: {s['reason']}")


def validate(data: Path = typer.Argument(..., help="a converted dataset folder")) -> None:
    """Check every record and array; exit 1 listing each problem. Example: geomola validate out/open_drawer"""
    from geomola.data.validate import checksum_note, validate_dataset

    problems = validate_dataset(data)
    note = checksum_note(data)
    if note:
        console.print(f"[yellow]note[/] {data}: {note}", highlight=False)
    if problems:
        for p in problems:
            console.print(f"[red]problem[/] {p}", highlight=False)
        console.print(f"[red]{len(problems)} problem(s)[/] in {data}")
        raise typer.Exit(1)
    console.print(f"[green]ok[/] {data}: every record and array is sound")


def preview(
    data: Path = typer.Argument(..., help="a converted dataset folder"),
    episode: int = typer.Option(0, "--episode", "-e", help="episode index"),
    out: Path = typer.Option(None, "--out", "-o", help="PNG path (default: DATA/preview/episode-K.png)"),
) -> None:
    """A PNG of RGB at the keyposes with the end-effector projected, and height-coloured pointmaps."""
    from geomola.data.dataset import open_dataset
    from geomola.data.preview import render_preview
    from geomola.errors import ConfigError

    ds = open_dataset(data)
    if not 0 <= episode < len(ds):
        raise ConfigError(f"--episode {episode}: the dataset has episodes 0..{len(ds) - 1}")
    path = render_preview(ds, episode, out or Path(data) / "preview" / f"episode-{episode}.png")
    console.print(f"[green]wrote[/] {path}")


def register(app: typer.Typer) -> None:
    """Add info, validate and preview to the main app."""
    app.command("info")(info)
    app.command("validate")(validate)
    app.command("preview")(preview)


def _stored(camera: dict) -> str:
    """How a camera's points are kept, for the one-line summary: '' (pointmaps), ' (depth)' or ' (rgb only)'."""
    if not camera["depth"]:
        return " (rgb only)"
    return " (depth)" if camera.get("geometry") == "depth" else ""
