"""`geomola convert calvin RAW OUT`: CALVIN split folders into a GeoMoLa dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer

from geomola.cli.convert import JOBS, ON_ERROR, OVERWRITE, PER_SHARD, QUIET, STORE, Store, run_conversion
from geomola.cli.options import OnError, parse_list, parse_size


def convert_calvin(
    raw: Path = typer.Argument(..., help="a split folder (training/, validation/) or a dataset root holding both"),
    out: Path = typer.Argument(..., help="dataset folder to create"),
    segments: Literal["lang", "play"] = typer.Option(
        "lang",
        "--segments",
        help="lang: annotated language segments; play: the recorded play episodes of ep_start_end_ids.npy",
    ),
    tasks: str = typer.Option(
        None,
        "--tasks",
        help="comma-separated task ids to keep (language segments only), e.g. open_drawer,move_slider_left",
    ),
    cameras: str = typer.Option("static,gripper", "--cameras", help="comma-separated: static,gripper"),
    keyposes: Literal["dda", "gripper-stop"] = typer.Option(
        "dda",
        "--keyposes",
        help="dda: 3D Diffuser Actor's CALVIN heuristic; gripper-stop: gripper changes and arm stops",
    ),
    image_size: str = typer.Option(
        None, "--image-size", help="N or HxW for every camera; default: as recorded (200 static, 84 gripper)"
    ),
    jobs: int = JOBS,
    on_error: OnError = ON_ERROR,
    overwrite: bool = OVERWRITE,
    episodes_per_shard: int = PER_SHARD,
    quiet: bool = QUIET,
    store: Store = STORE,
) -> None:
    """CALVIN -> OUT. Example: geomola convert calvin task_D_D/training out/calvin_d --tasks open_drawer --jobs 2"""
    from geomola.pipelines.calvin import CalvinSource

    source = CalvinSource(
        segments=segments,
        tasks=parse_list(tasks) or None,
        cameras=parse_list(cameras),
        keyposes=keyposes,
        image_size=parse_size(image_size),
    )
    run_conversion(source, raw, out, jobs, on_error, overwrite, episodes_per_shard, quiet, store)


def register(app: typer.Typer) -> None:
    """Add the `calvin` command to the convert group."""
    app.command("calvin")(convert_calvin)
