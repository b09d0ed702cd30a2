"""`geomola pretrain --data OUT --out RUN`: pointmap + RGB VAEs, then the motion-latent model."""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

import typer

from geomola.cli.console import console
from geomola.cli.options import PresetName, Threads, apply_threads, parse_list
from geomola.cli.usage import usage_mistake


def pretrain(
    data: list[str] = typer.Option(
        None,
        "--data",
        help="converted dataset folder, or a webdataset export (its folder, index.json path/URL, or a shard pattern); "
        "repeat for several converted datasets (more demos, videos without actions): trained on together, "
        "held-out episodes taken from each",
    ),
    out: Path = typer.Option(None, "--out", help="run folder to create (or resume)"),
    evaluate: Path = typer.Option(
        None,
        "--eval",
        help="evaluate the future prediction of this finished run again (no training); "
        "with --data: on every episode of those converted datasets, writing nothing",
    ),
    val_episodes: float = typer.Option(
        None, "--val-episodes", help="held-out episodes: a fraction (< 1) or a count, by a seeded split"
    ),
    preset: PresetName = typer.Option("tiny", "--preset", help="tiny, rlbench, calvin or aloha"),
    stage: Literal["all", "vae", "latents"] = typer.Option(
        "all", "--stage", help="all, vae (the two VAEs) or latents (the motion-latent model)"
    ),
    init_vae: Path = typer.Option(
        None, "--init-vae", help="pretrained diffusers VAE folder for the RGB VAE (e.g. Stable Video Diffusion's)"
    ),
    cache_latents: bool = typer.Option(False, "--cache-latents", help="encode all frames once with the frozen VAEs"),
    vae_run: Path = typer.Option(
        None, "--vae-run", help="with --stage latents: take the VAEs from this earlier run (ablations)"
    ),
    branches: str = typer.Option(
        None, "--branches", help="pointmap,rgb (default), pointmap (w/o RGB) or rgb (w/o pointmap)"
    ),
    text: Optional[Literal["auto", "builtin", "stored", "clip", "none"]] = typer.Option(
        None, "--text", help="instruction encoder: auto, builtin, stored, clip or none"
    ),
    clip_path: Path = typer.Option(None, "--clip-path", help="local CLIP text model folder (with --text clip)"),
    cameras: str = typer.Option(None, "--cameras", help="comma-separated camera names (default: the dataset's first)"),
    steps: int = typer.Option(None, "--steps", help="optimiser steps of stage latents"),
    vae_steps: int = typer.Option(
        None, "--vae-steps", help="optimiser steps of each VAE (the RGB VAE's too, also with --init-vae)"
    ),
    config: Path = typer.Option(None, "--config", help="YAML/JSON file overriding the preset"),
    overrides: list[str] = typer.Option([], "--set", help="dotted override, e.g. --set model.codebook.num_codes=32"),
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out with its saved config"),
    moving_threshold: float = typer.Option(
        None,
        "--moving-threshold",
        help="metres of true displacement above which the evaluation counts a future pixel as moving (default 0.01)",
    ),
    log: Optional[Literal["tensorboard"]] = typer.Option(
        None, "--log", help="tensorboard: also log every metric to TensorBoard event files in each stage's folder"
    ),
    threads: Threads = None,
) -> None:
    """Learn geometry-aware motion latents. Example: geomola pretrain --data out/open_drawer --out runs/pt --preset tiny"""
    from geomola.cli.run_lock import run_folder_lock
    from geomola.runs.config import command_config, parse_override
    from geomola.train.distributed import cleanup
    from geomola.train.pretrain import evaluate_pretrain, run_pretrain

    if evaluate is not None:
        apply_threads(threads)
        evaluate_pretrain(evaluate, log=console.print, moving_threshold_m=moving_threshold, data=data or None)
        return
    if not data or out is None:
        usage_mistake("needs --data OUT and --out RUN (or --eval RUN)")
    values = dict(parse_override(o) for o in overrides)
    flags = {
        "options.init_vae": None if init_vae is None else str(init_vae),
        "options.cache_latents": cache_latents or None,
        "options.vae_run": None if vae_run is None else str(vae_run),
        "model.branches": parse_list(branches) or None,
        "model.text.kind": text,
        "model.text.clip_path": None if clip_path is None else str(clip_path),
        "model.cameras": parse_list(cameras) or None,
        "train.steps": steps,
        "vae_train.steps": vae_steps,
        "train.log": [log] if log else None,
        "vae_train.log": [log] if log else None,
        "options.rgb_vae_steps": vae_steps,  # each VAE: the RGB one too (the tiny preset sets its own)
        "data.val_episodes": val_episodes,
        "options.moving_threshold_m": moving_threshold,
    }
    values.update({k: v for k, v in flags.items() if v is not None})
    if steps is not None:
        values["train.epochs"] = None
    cfg = command_config("pretrain", preset, config, values, out, resume)
    apply_threads(threads, cfg.options.max_threads)
    with run_folder_lock(out):
        run_pretrain(cfg, data, out, stage=stage, resume=resume, log=console.print)
    cleanup()  # under torchrun: leave the process group together, not at interpreter teardown


def register(app: typer.Typer) -> None:
    """Attach `geomola pretrain` to the app."""
    app.command("pretrain")(pretrain)
