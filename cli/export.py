"""`geomola export webdataset OUT WDS --for pretrain|policy`: a dataset's training samples as tar shards."""

from __future__ import annotations

from pathlib import Path

import typer

from geomola.cli.console import console
from geomola.cli.options import parse_list

app = typer.Typer(help="Export a converted dataset's training samples for other loaders.", no_args_is_help=True)


@app.command("webdataset")
def webdataset(
    out: Path = typer.Argument(..., help="converted dataset folder"),
    wds: Path = typer.Argument(..., help="export folder to create (or complete, after an interruption)"),
    kind: str = typer.Option(..., "--for", help="pretrain (frame windows) or policy (keypose samples)"),
    preset: str = typer.Option("tiny", "--preset", help="the trainer's preset: tiny, rlbench, calvin or aloha"),
    config: Path = typer.Option(None, "--config", help="the trainer's YAML/JSON config file overriding the preset"),
    overrides: list[str] = typer.Option([], "--set", help="the trainer's dotted overrides, e.g. --set model.window=2"),
    cameras: str = typer.Option(None, "--cameras", help="comma-separated camera names (as the trainer's --cameras)"),
    latents: Path = typer.Option(None, "--latents", help="policy: pretraining run whose motion-latent codes go into the samples"),
    no_latents: bool = typer.Option(False, "--no-latents", help="policy: samples without motion-latent codes"),
    shard_size: str = typer.Option("1GB", "--shard-size", help="target shard size, e.g. 1GB, 200MB, 512MiB"),
    workers: int = typer.Option(0, "--workers", help="processes writing shards in parallel (0: this one)"),
    seed: int = typer.Option(0, "--seed", help="seed of the order samples are written in"),
) -> None:
    """Write the exact samples the trainer's sampler yields as webdataset shards. Example:
    geomola export webdataset out/calvin wds/calvin --for policy --preset calvin --shard-size 1GB"""
    import geomola
    from geomola.data.wds_export import export_training_samples, parse_bytes
    from geomola.runs.config import load_config, parse_override
    from geomola.errors import ConfigError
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
    train, val, spec = export_sets(kind, cfg, ds, None if latents is None else str(latents))
    total = len(train) + (len(val) if val is not None else 0)
    options = {"preset": preset, "sampler": spec}
    with Progress(total, f"export {kind}") as bar:
        index = export_training_samples(ds, wds, kind, {"train": train, "val": val}, shard_bytes, options=options,
                                        seed=seed, workers=workers, progress=bar.advance)
    for split, info in index["splits"].items():
        size = sum(s["bytes"] for s in info["shards"]) / 1e6
        console.print(f"{split}: {info['samples']} samples in {len(info['shards'])} shards ({size:.1f} MB)")
    console.print(f"wrote {wds} (train with --data {wds})")


def register(root: typer.Typer) -> None:
    """Attach the `geomola export` group to the app."""
    root.add_typer(app, name="export")
