"""`geomola export webdataset OUT WDS --for pretrain|policy`: a dataset's training samples as tar shards."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer

from geomola.cli.console import console
from geomola.cli.options import PresetName, Threads, apply_threads, parse_list

app = typer.Typer(help="Export a converted dataset's training samples for other loaders.", no_args_is_help=True)


@app.command("webdataset")
def webdataset(
    out: Path = typer.Argument(..., help="converted dataset folder"),
    wds: Path = typer.Argument(..., help="export folder to create (or complete, after an interruption)"),
    kind: Literal["pretrain", "policy"] = typer.Option(
        ..., "--for", help="pretrain (frame windows) or policy (keypose samples)"
    ),
    preset: PresetName = typer.Option("tiny", "--preset", help="the trainer's preset: tiny, rlbench, calvin or aloha"),
    config: Path = typer.Option(None, "--config", help="the trainer's YAML/JSON config file overriding the preset"),
    overrides: list[str] = typer.Option([], "--set", help="the trainer's dotted overrides, e.g. --set model.window=2"),
    cameras: str = typer.Option(None, "--cameras", help="comma-separated camera names (as the trainer's --cameras)"),
    latents: Path = typer.Option(
        None, "--latents", help="policy: pretraining run whose motion-latent codes go into the samples"
    ),
    no_latents: bool = typer.Option(False, "--no-latents", help="policy: samples without motion-latent codes"),
    shard_size: str = typer.Option("1GB", "--shard-size", help="target shard size, e.g. 1GB, 200MB, 512MiB"),
    workers: int = typer.Option(0, "--workers", help="processes writing shards in parallel (0: this one)"),
    seed: int = typer.Option(0, "--seed", help="seed of the order samples are written in"),
    threads: Threads = None,
) -> None:
    """Write the exact samples the trainer's sampler yields as webdataset shards. Example:
    geomola export webdataset out/calvin wds/calvin --for policy --preset calvin --shard-size 1GB"""
    import geomola
    from geomola.data.wds_export import export_training_samples, parse_bytes
    from geomola.errors import ConfigError
    from geomola.runs.config import load_config, parse_override
    from geomola.runs.progress import Progress
    from geomola.runs.sample_spec import KINDS, export_sets

    if kind not in KINDS:
        raise ConfigError(f"--for must be one of {', '.join(KINDS)}, got {kind!r}")
    shard_bytes = parse_bytes(shard_size)
    values = dict(parse_override(o) for o in overrides)
    if cameras:
        values["model.cameras"] = parse_list(cameras)
    if no_latents:
        values["model.no_latents"] = True
    cfg = load_config(f"{kind}/{preset}", config, values)
    ds = geomola.open_dataset(out)
    apply_threads(threads)  # sample building, and with --latents the motion-latent encoder that labels them
    train, val, spec = export_sets(kind, cfg, ds, None if latents is None else str(latents))
    total = len(train) + (len(val) if val is not None else 0)
    options = {"preset": preset, "sampler": spec}
    with Progress(total, f"export {kind}") as bar:
        index = export_training_samples(
            ds,
            wds,
            kind,
            {"train": train, "val": val},
            shard_bytes,
            options=options,
            seed=seed,
            workers=workers,
            progress=bar.advance,
        )
    for split, info in index["splits"].items():
        size = sum(s["bytes"] for s in info["shards"]) / 1e6
        console.print(f"{split}: {info['samples']} samples in {len(info['shards'])} shards ({size:.1f} MB)")
    console.print(f"wrote {wds} (train with --data {wds})")


def _scene_file(
    out: Path,
    file: Path | None,
    episode: int,
    frame: int,
    fmt: str,
    cameras: str | None,
    max_points: int | None,
    voxel: float | None,
    clean: bool,
) -> None:
    """Shared body of `export ply` and `export glb`: one frame's points, frusta and end-effector path."""
    import geomola
    from geomola.cli.view import check_episode
    from geomola.eval.outliers import make_point_filter
    from geomola.eval.scene_export import export_scene

    ds = geomola.open_dataset(out)
    check_episode(ds, episode)
    path = file or Path(out) / "views" / f"episode_{episode}_frame_{frame}.{fmt}"
    export_scene(
        ds,
        episode,
        frame,
        path,
        fmt,
        cameras=parse_list(cameras) or None,
        max_points=max_points,
        point_filter=make_point_filter(voxel, clean),
    )
    console.print(f"wrote {path}")


def _scene_command(fmt: str):
    """`geomola export ply|glb OUT --episode K --frame T`."""

    def command(
        out: Path = typer.Argument(..., help="converted dataset folder"),
        episode: int = typer.Option(0, "--episode", "-e", help="episode index"),
        frame: int = typer.Option(0, "--frame", help="frame index within the episode"),
        file: Path = typer.Option(None, "--file", help=f"file to write (default: OUT/views/episode_K_frame_T.{fmt})"),
        cameras: str = typer.Option(None, "--cameras", help="comma-separated cameras (default: all)"),
        max_points: int = typer.Option(None, "--max-points", min=1, help="at most this many scene points"),
        voxel: float = typer.Option(None, "--voxel", min=0.0, help="voxel downsampling edge in metres (open3d)"),
        clean: bool = typer.Option(False, "--clean", help="drop flying points by statistical outlier removal (open3d)"),
    ) -> None:
        _scene_file(out, file, episode, frame, fmt, cameras, max_points, voxel, clean)

    command.__doc__ = (
        f"One frame's coloured scene points, camera frusta and end-effector path as {fmt.upper()} "
        f"(any 3D viewer). Example: geomola export {fmt} out/rlbench --episode 0 --frame 10"
    )
    return command


for _fmt in ("ply", "glb"):
    app.command(_fmt)(_scene_command(_fmt))


def register(root: typer.Typer) -> None:
    """Attach the `geomola export` group to the app."""
    from geomola.cli import export_ecosystem

    export_ecosystem.register(app)  # lerobot, 3dda
    root.add_typer(app, name="export")
