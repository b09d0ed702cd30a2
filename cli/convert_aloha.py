"""`geomola convert aloha RAW OUT --calibration cams.json`: ALOHA HDF5 episodes into a GeoMoLa dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer

from geomola.cli.convert import JOBS, ON_ERROR, OVERWRITE, PER_SHARD, QUIET, STORE, Store, run_conversion
from geomola.cli.options import OnError, parse_list, parse_size


def convert_aloha(
    raw: Path = typer.Argument(..., help="an episode_N.hdf5 file, a task folder of them, or a folder of task folders"),
    out: Path = typer.Argument(..., help="dataset folder to create"),
    calibration: Path = typer.Option(
        None,
        "--calibration",
        help="camera calibration JSON (schema: geomola/schemas/calibration.schema.json); default RAW/calibration.json",
    ),
    cameras: str = typer.Option(
        None, "--cameras", help="comma-separated camera names; default: every calibrated camera in the files"
    ),
    rgb_only: bool = typer.Option(
        False, "--rgb-only", help="keep cameras without a depth dataset as RGB only (no pointmap)"
    ),
    depth_scale: float = typer.Option(
        None,
        "--depth-scale",
        help="metres per stored depth unit for every camera; default: the calibration's, else 0.001 for uint16 (mm), 1.0 for float (m)",
    ),
    fps: float = typer.Option(None, "--fps", help="recording rate; default: the file's fps attribute, else 50"),
    instruction: str = typer.Option(None, "--instruction", help="instruction of every episode"),
    instructions: Path = typer.Option(
        None,
        "--instructions",
        help='JSON map {"episode_0.hdf5": "instruction", ...} (file name or path relative to RAW); default RAW/instructions.json when present',
    ),
    image_size: str = typer.Option(None, "--image-size", help="N or HxW for every camera; default: as recorded"),
    ee_pose: Literal["auto", "file", "fk"] = typer.Option(
        "auto", "--ee-pose", help="auto: /observations/ee_pose when present, else forward kinematics; file; fk"
    ),
    jobs: int = JOBS,
    on_error: OnError = ON_ERROR,
    overwrite: bool = OVERWRITE,
    episodes_per_shard: int = PER_SHARD,
    quiet: bool = QUIET,
    store: Store = STORE,
) -> None:
    """ALOHA -> OUT. Example: geomola convert aloha data/sim_transfer_cube out/transfer --calibration cams.json --instruction "transfer the cube" """
    from geomola.pipelines.aloha import AlohaSource

    source = AlohaSource(
        calibration=calibration,
        cameras=parse_list(cameras) or None,
        rgb_only=rgb_only,
        depth_scale=depth_scale,
        fps=fps,
        instruction=instruction,
        instructions_file=instructions,
        image_size=parse_size(image_size),
        ee_pose=ee_pose,
    )
    run_conversion(source, raw, out, jobs, on_error, overwrite, episodes_per_shard, quiet, store)


def register(app: typer.Typer) -> None:
    """Add the `aloha` command to the convert group."""
    app.command("aloha")(convert_aloha)
