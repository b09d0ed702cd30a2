"""`geomola export lerobot|3dda OUT DEST`: a converted dataset in the formats of LeRobot and 3D Diffuser Actor."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer

from geomola.cli.console import console
from geomola.cli.options import parse_list


def export_lerobot_cmd(
    out: Path = typer.Argument(..., exists=True, file_okay=False, help="converted dataset folder"),
    dest: Path = typer.Argument(..., help="LeRobotDataset v3.0 folder to create"),
    video: Literal["lossless", "h264", "av1"] = typer.Option(
        "lossless",
        "--video",
        help="lossless (libx264rgb: RGB converts back bit for bit), h264 or av1 (lossy, smaller; LeRobot's own default is av1)",
    ),
    episodes_per_file: int = typer.Option(
        100, "--episodes-per-file", help="episodes per data parquet and per mp4 file"
    ),
) -> None:
    """Write a LeRobotDataset v3.0 (parquet frames, mp4 per camera, meta/info.json, stats, tasks, episodes)
    with pointmaps and per-frame cameras as extra features. Example: geomola export lerobot out/transfer lerobot/transfer"""
    import geomola
    from geomola.data.lerobot_export import export_lerobot
    from geomola.runs.progress import Progress

    total = len(geomola.open_dataset(out))
    with Progress(total, "export lerobot") as bar:
        info = export_lerobot(out, dest, codec=video, episodes_per_file=episodes_per_file, progress=bar.advance)
    console.print(
        f"wrote {dest}: LeRobotDataset {info['codebase_version']}, {info['total_episodes']} episodes, "
        f"{info['total_frames']} frames, {info['total_tasks']} tasks, video {video}"
    )


def export_3dda_cmd(
    out: Path = typer.Argument(
        ...,
        exists=True,
        file_okay=False,
        help="converted dataset folder (one arm, cameras of one size, all with depth)",
    ),
    dest: Path = typer.Argument(..., help="folder to create: DEST/TASK+VARIATION/epN.dat"),
    cameras: str = typer.Option(
        None, "--cameras", help="comma-separated camera names in 3D Diffuser Actor's order; default: all"
    ),
) -> None:
    """Write 3D Diffuser Actor's packaged .dat episodes (keyframe observations). Example:
    geomola export 3dda out/open_drawer 3dda/train  (then train 3D Diffuser Actor with --dataset 3dda/train)"""
    import geomola
    from geomola.data.dda_export import export_3dda
    from geomola.runs.progress import Progress

    total = len(geomola.open_dataset(out))
    with Progress(total, "export 3dda") as bar:
        counts = export_3dda(out, dest, cameras=parse_list(cameras) or None, progress=bar.advance)
    console.print(
        f"wrote {dest}: {sum(counts.values())} episodes in {len(counts)} task+variation folders "
        f"({', '.join(sorted(counts))}); instruction texts in instructions.json"
    )


def register(app: typer.Typer) -> None:
    """Add `lerobot` and `3dda` to the export group."""
    app.command("lerobot")(export_lerobot_cmd)
    app.command("3dda")(export_3dda_cmd)
