"""`geomola train-policy --data OUT --latents RUN --out POLICY`: the latent-conditioned 3D diffusion policy."""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

import typer

from geomola.cli.console import console
from geomola.cli.options import PresetName, Threads, apply_threads, parse_list
from geomola.cli.usage import usage_mistake


def train_policy(
    data: str = typer.Option(
        ...,
        "--data",
        help="converted dataset folder, or a webdataset export (its folder, index.json path/URL, or a shard pattern)",
    ),
    out: Path = typer.Option(..., "--out", help="policy run folder to create (or resume)"),
    latents: Path = typer.Option(None, "--latents", help="pretraining run folder (frozen encoder + codebook)"),
    no_latents: bool = typer.Option(
        False, "--no-latents", help="condition on the instruction only (3D Diffuser Actor baseline)"
    ),
    condition: Optional[Literal["latents", "language", "both"]] = typer.Option(
        None,
        "--condition",
        help="what the policy attends to: latents (the motion latents, the paper's; default with --latents), "
        "language (the instruction; default with --no-latents) or both",
    ),
    preset: PresetName = typer.Option("tiny", "--preset", help="tiny, rlbench, calvin or aloha"),
    backbone: Optional[Literal["cnn", "clip-rn50"]] = typer.Option(
        None, "--backbone", help="cnn (from scratch, default) or clip-rn50 (frozen)"
    ),
    backbone_weights: Path = typer.Option(
        None,
        "--backbone-weights",
        help="local CLIP ResNet-50 weights (OpenAI CLIP .pt, a state dict, safetensors, or a 3D Diffuser Actor checkpoint) with --backbone clip-rn50",
    ),
    cameras: str = typer.Option(
        None, "--cameras", help="comma-separated camera names (default: the dataset's first ones)"
    ),
    steps: int = typer.Option(None, "--steps", help="optimiser steps (instead of the preset's epochs)"),
    config: Path = typer.Option(None, "--config", help="YAML/JSON file overriding the preset"),
    overrides: list[str] = typer.Option([], "--set", help="dotted override, e.g. --set model.embedding_dim=96"),
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out with its saved config"),
    log: Optional[Literal["tensorboard"]] = typer.Option(
        None, "--log", help="tensorboard: also log every metric to TensorBoard event files in POLICY/tensorboard/"
    ),
    threads: Threads = None,
) -> None:
    """Train the 3D diffusion policy. Example: geomola train-policy --data out/open_drawer --latents runs/pt --out runs/policy"""
    from geomola.cli.run_lock import run_folder_lock
    from geomola.runs.config import command_config, parse_override
    from geomola.runs.layout import POLICY_LATENT_DIR
    from geomola.train.distributed import cleanup
    from geomola.train.policy import run_train_policy

    check_condition(condition, no_latents, latents)
    values = dict(parse_override(o) for o in overrides)
    flags = {
        "model.no_latents": True if no_latents else None,
        "model.condition": condition,
        "model.backbone": backbone,
        "model.backbone_weights": None if backbone_weights is None else str(backbone_weights.resolve()),
        "model.cameras": parse_list(cameras) or None,
        "train.steps": steps,
        "train.log": [log] if log else None,
    }
    values.update({k: v for k, v in flags.items() if v is not None})
    if steps is not None:
        values["train.epochs"] = None
    cfg = command_config("policy", preset, config, values, out, resume)
    model = cfg.model.with_default_condition()
    own_copy = resume and (out / POLICY_LATENT_DIR).is_dir()  # a resumed run's copy of its pretraining run
    if model.reads_latents and latents is None and not cfg.options.latents and not own_copy:
        hint = "" if condition else "; or pass --no-latents"
        usage_mistake(f"--condition {model.conditioning} needs --latents RUN (a pretraining run){hint}")
    apply_threads(threads)
    with run_folder_lock(out):
        result = run_train_policy(cfg, data, out, latents=latents, resume=resume, log=console.print)
    cleanup()  # under torchrun: leave the process group together, not at interpreter teardown
    val = result.get("val") or {}
    console.print(
        f"policy trained to step {result['step']} -> {out}"
        + (f"; validation loss {val['loss']:.4f}" if "loss" in val else "")
    )


def check_condition(condition: str | None, no_latents: bool, latents: Path | None) -> None:
    """Refuse --condition against --no-latents / --latents (a usage mistake, exit 2)."""
    if no_latents and condition in ("latents", "both"):
        usage_mistake(f"--no-latents contradicts --condition {condition} (which reads motion latents)")
    if latents is not None and (no_latents or condition == "language"):
        flag = "--no-latents" if no_latents else "--condition language"
        usage_mistake(f"--latents RUN is unused with {flag}: drop one of them")


def register(app: typer.Typer) -> None:
    """Attach `geomola train-policy` to the app."""
    app.command("train-policy")(train_policy)
