"""`geomola convert SOURCE RAW OUT`: raw recordings into the sharded pointmap-video dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer

from geomola.cli.console import console
from geomola.cli.options import OnError, parse_list, parse_size

app = typer.Typer(help="Convert raw recordings (RLBench, CALVIN, ALOHA) into a GeoMoLa dataset.", no_args_is_help=True)

JOBS = typer.Option(1, "--jobs", "-j", help="worker processes decoding frames")
ON_ERROR = typer.Option(
    "fail", "--on-error", help="fail: stop at the first bad episode; skip: convert the rest and record why"
)
OVERWRITE = typer.Option(False, "--overwrite", help="replace an existing dataset at OUT")
PER_SHARD = typer.Option(16, "--episodes-per-shard", help="episodes per shard folder")
QUIET = typer.Option(False, "--quiet", "-q", help="no progress bar or summary")
STORE = typer.Option(
    "pointmap",
    "--store",
    help="pointmap: world xyz per pixel (float16); depth: depth with the cameras, 3x fewer bytes, pointmaps derived on read",
)
Store = Literal["pointmap", "depth"]


def run_conversion(
    source,
    raw: Path,
    out: Path,
    jobs: int,
    on_error: OnError,
    overwrite: bool,
    episodes_per_shard: int,
    quiet: bool,
    store: Store = "pointmap",
) -> None:
    """Run the shared driver and print a one-paragraph summary."""
    from geomola.pipelines.driver import ConvertOptions, convert

    opts = ConvertOptions(
        jobs=jobs,
        on_error=on_error,
        overwrite=overwrite,
        episodes_per_shard=episodes_per_shard,
        show_progress=not quiet,
        store=store,
    )
    manifest = convert(source, raw, out, opts)
    if not quiet:
        console.print(
            f"[green]wrote[/] {out}: {manifest.num_episodes} episodes, {manifest.num_frames} frames, "
            f"cameras {[c.name for c in manifest.cameras]}, {len(manifest.shards)} shard(s)"
        )
        for s in manifest.skipped:
            console.print(f"[yellow]skipped[/] {s.path}: {s.reason}")


@app.command("rlbench")
def convert_rlbench(
    raw: Path = typer.Argument(..., help="a task folder or a folder of task folders (PerAct or upstream layout)"),
    out: Path = typer.Argument(..., help="dataset folder to create"),
    cameras: str = typer.Option(
        "front", "--cameras", help="comma-separated: front,left_shoulder,right_shoulder,overhead,wrist"
    ),
    image_size: str = typer.Option(None, "--image-size", help="N or HxW; default: as recorded"),
    jobs: int = JOBS,
    on_error: OnError = ON_ERROR,
    overwrite: bool = OVERWRITE,
    episodes_per_shard: int = PER_SHARD,
    quiet: bool = QUIET,
    store: Store = STORE,
) -> None:
    """RLBench demos -> OUT. Example: geomola convert rlbench data/open_drawer out/open_drawer --jobs 2"""
    from geomola.pipelines.rlbench import RLBenchSource

    source = RLBenchSource(cameras=parse_list(cameras), image_size=parse_size(image_size))
    run_conversion(source, raw, out, jobs, on_error, overwrite, episodes_per_shard, quiet, store)


def _register_other_sources() -> None:
    """CALVIN, ALOHA, LeRobot and 3D Diffuser Actor commands live in their own modules."""
    for name in ("convert_calvin", "convert_aloha", "convert_ecosystem"):
        try:
            module = __import__(f"geomola.cli.{name}", fromlist=["register"])
        except ModuleNotFoundError as exc:
            if exc.name != f"geomola.cli.{name}":
                raise
            continue
        module.register(app)


_register_other_sources()
