"""`geomola convert lerobot|3dda RAW OUT`: LeRobot datasets and 3D Diffuser Actor's .dat episodes into a GeoMoLa dataset."""

from __future__ import annotations

from pathlib import Path

import typer

from geomola.cli.console import console
from geomola.cli.convert import (
    JOBS,
    ON_ERROR,
    OVERWRITE,
    PER_SHARD,
    QUIET,
    STORE,
    Store,
    run_conversion,
)
from geomola.cli.options import OnError, parse_list


def convert_lerobot(
    raw: Path = typer.Argument(..., help="a LeRobotDataset folder (v2.1 or v3.0: meta/info.json, data/, videos/)"),
    out: Path = typer.Argument(..., help="dataset folder to create"),
    calibration: Path = typer.Option(
        None,
        "--calibration",
        help="camera calibration JSON for datasets with depth (schema: geomola/schemas/calibration.schema.json); LeRobot stores no camera model",
    ),
    rgb_only: bool = typer.Option(
        False, "--rgb-only", help="keep cameras without depth as RGB only (for pretraining's RGB branch)"
    ),
    cameras: str = typer.Option(
        None, "--cameras", help="comma-separated camera names (observation.images.NAME); default: all"
    ),
    depth_scale: float = typer.Option(
        None,
        "--depth-scale",
        help="metres per stored depth unit; default: the calibration's, else 0.001 for integer depth, 1.0 for float",
    ),
    ee_key: str = typer.Option(
        None, "--ee-key", help="feature holding n_arms x [x, y, z, qx, qy, qz, qw, gripper] end-effector states"
    ),
    jobs: int = JOBS,
    on_error: OnError = ON_ERROR,
    overwrite: bool = OVERWRITE,
    episodes_per_shard: int = PER_SHARD,
    quiet: bool = QUIET,
    store: Store = STORE,
) -> None:
    """LeRobot -> OUT. Example: geomola convert lerobot lerobot/pusht out/pusht --rgb-only"""
    from geomola.pipelines.lerobot import LeRobotSource

    source = LeRobotSource(
        calibration=calibration,
        rgb_only=rgb_only,
        cameras=parse_list(cameras) or None,
        depth_scale=depth_scale,
        ee_key=ee_key,
    )
    run_conversion(source, raw, out, jobs, on_error, overwrite, episodes_per_shard, quiet, store)
    if source.lacks and not quiet:
        console.print("[yellow]the dataset lacks[/] " + "; ".join(source.lacks))


def convert_3dda(
    raw: Path = typer.Argument(..., help="a folder of TASK+VARIATION/epN.dat files (or one .dat file)"),
    out: Path = typer.Argument(..., help="dataset folder to create"),
    cameras: str = typer.Option(
        None,
        "--cameras",
        help="comma-separated names of the stored cameras, in order; default: the files' camera dicts",
    ),
    calibration: Path = typer.Option(
        None, "--calibration", help="camera calibration JSON; default: cameras fitted to each pointmap"
    ),
    jobs: int = JOBS,
    on_error: OnError = ON_ERROR,
    overwrite: bool = OVERWRITE,
    episodes_per_shard: int = PER_SHARD,
    quiet: bool = QUIET,
) -> None:
    """3D Diffuser Actor .dat -> OUT (keyframe observations only: each frame is a keyframe, the next
    keypose is extras/action). Example: geomola convert 3dda Peract_packaged/train out/peract"""
    from geomola.pipelines.dda import DDASource

    source = DDASource(cameras=parse_list(cameras) or None, calibration=calibration)
    run_conversion(source, raw, out, jobs, on_error, overwrite, episodes_per_shard, quiet)
    if not quiet:
        console.print(
            "frames are keyframe observations: keypose policies train on them; frame-rate pretraining "
            "windows and joint-space data are not available from .dat files"
        )


def register(app: typer.Typer) -> None:
    """Add the `lerobot` and `3dda` commands to the convert group."""
    app.command("lerobot")(convert_lerobot)
    app.command("3dda")(convert_3dda)
