"""Loading a trained pretraining run (frozen VAEs + motion-latent model), and copying what a policy
needs of it into the policy's own folder so that the policy folder rebuilds itself alone."""

from __future__ import annotations

import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import torch

from geomola.errors import InputError
from geomola.models.latent_model import LatentModel
from geomola.models.pointmap_coding import lowpass_channels
from geomola.models.pretrain_presets import LatentModelConfig, check_branches
from geomola.models.vae import KLAutoencoder, check_lowpass, load_diffusers_vae
from geomola.runs.checkpoint import (
    CKPT_DIR,
    FORMAT_VERSION,
    LATEST_NAME,
    STATE_NAME,
    WEIGHTS_NAME,
    load_checkpoint,
    resolve_checkpoint,
)
from geomola.runs.config import load_run_config
from geomola.runs.layout import CONFIG_NAME, LATENT_DIR, POLICY_LATENT_DIR, VAE_DIR, resolve_saved_path
from geomola.runs.pretrain_config import PretrainConfig


def load_vaes(run: Path, m: LatentModelConfig) -> dict[str, KLAutoencoder]:
    """The frozen VAEs stage vae wrote into run/vae/, one per enabled branch."""
    vaes = {}
    for branch in check_branches(m.branches):
        folder = run / VAE_DIR / branch
        if not (folder / "config.json").is_file():
            raise InputError(folder, "no trained VAE here: run `geomola pretrain --stage vae` first")
        vaes[branch] = check_lowpass(load_diffusers_vae(folder, m.vae), lowpass_channels(m, branch), folder)
    return vaes


def vae_folder(run: Path, cfg: PretrainConfig) -> Path:
    """The run folder whose vae/ the motion-latent model of `run` was trained over (options.vae_run)."""
    return resolve_saved_path(cfg.options.vae_run, run) if cfg.options.vae_run else run


def load_pretrain_config(run: str | Path) -> PretrainConfig:
    """The stage-latents config of a pretraining run folder; InputError for any other folder."""
    run = Path(run)
    cfg = load_run_config(run / LATENT_DIR)
    if not isinstance(cfg, PretrainConfig):
        raise InputError(run, f"is a {cfg.kind!r} run, not a pretrain run")
    return cfg


def load_latent_model(run: str | Path, device: str = "cpu") -> LatentModel:
    """The trained motion-latent model of a pretrain run folder (latest checkpoint), in eval mode."""
    run = Path(run)
    cfg = load_pretrain_config(run)
    m = cfg.latent_config()
    model = LatentModel.from_config(m, load_vaes(vae_folder(run, cfg), m))
    load_checkpoint(run / LATENT_DIR, {"latent_model": model})
    return model.to(device).eval()


@dataclass
class LoadedRun:
    """A pretraining run's frozen motion-latent model and what its users need from its config."""

    path: Path
    step: int
    model: LatentModel
    val_episodes: float = 0.1
    val_seed: int = 0
    stride: int = 1
    future: str = "stride"

    @property
    def cfg(self) -> LatentModelConfig:
        """The model's LatentModelConfig."""
        return self.model.cfg

    @property
    def window(self) -> int:
        """w: the number of future frames the model predicts."""
        return int(self.cfg.window)

    @property
    def num_codes(self) -> int:
        """Codebook size K."""
        return int(self.cfg.codebook.num_codes)

    @property
    def positions(self) -> int:
        """n_s: code positions per frame."""
        return int(self.cfg.encoder.n_queries)


def load_run(run_dir: str | Path, device: str | torch.device | None = None) -> LoadedRun:
    """Rebuild a `geomola pretrain` run's latent model at its latest checkpoint, frozen, in eval mode.

    The checkpoint step, the val split and the window stride and future come from the run's stage-latents folder.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(run_dir, "no such pretraining run folder")
    stage = run_dir / LATENT_DIR
    if not stage.is_dir():
        raise InputError(run_dir, f"has no {LATENT_DIR}/ folder: run `geomola pretrain --stage latents` first")
    cfg = load_run_config(stage)
    if not isinstance(cfg, PretrainConfig):
        raise InputError(stage / "config.yaml", f"is a {cfg.kind!r} run, not a pretraining run")
    dev = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    ckpt = resolve_checkpoint(stage)
    match = re.fullmatch(r"step-(\d+)", ckpt.name)
    if match is None:
        raise InputError(ckpt, "checkpoint folder name is not step-N")
    model = load_latent_model(run_dir, device=str(dev))
    model.requires_grad_(False)
    return LoadedRun(
        path=run_dir,
        step=int(match.group(1)),
        model=model,
        val_episodes=float(cfg.data.val_episodes),
        val_seed=int(cfg.data.val_seed),
        stride=int(cfg.options.stride),
        future=cfg.options.future,
    )


def copy_latent_run(run: LoadedRun, dest: str | Path) -> Path:
    """Copy what rebuilds `run`'s frozen model into `dest` (a policy's latent_run/): the stage-latents
    config, the weights of the loaded checkpoint and the VAE folders of its branches.

    The copy is assembled under a temporary name and renamed into place; an existing copy is kept.
    """
    dest = Path(dest)
    if (dest / LATENT_DIR / CONFIG_NAME).is_file():
        return dest
    cfg = load_pretrain_config(run.path)
    ckpt = resolve_checkpoint(run.path / LATENT_DIR)
    tmp = dest.with_name(f".{dest.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    step_dir = tmp / LATENT_DIR / CKPT_DIR / ckpt.name
    step_dir.mkdir(parents=True)
    shutil.copy2(ckpt / WEIGHTS_NAME, step_dir / WEIGHTS_NAME)
    torch.save({"format": FORMAT_VERSION, "step": run.step}, step_dir / STATE_NAME)  # weights only: no optimiser
    (step_dir.parent / LATEST_NAME).write_text(ckpt.name + "\n")
    vaes = vae_folder(run.path, cfg)
    for branch in check_branches(cfg.model.branches):
        shutil.copytree(vaes / VAE_DIR / branch, tmp / VAE_DIR / branch)
    options = cfg.options.model_copy(update={"vae_run": None})  # the VAEs now sit beside the copy
    cfg.model_copy(update={"options": options}).save(tmp / LATENT_DIR / CONFIG_NAME)
    tmp.replace(dest)
    return dest


def policy_latent_run(policy_dir: str | Path, latents: str | None) -> Path:
    """The pretraining run a policy folder uses: its own copy (latent_run/) when present, else `latents`
    (options.latents, absolute or relative to the policy folder)."""
    policy_dir = Path(policy_dir)
    own = policy_dir / POLICY_LATENT_DIR
    if (own / LATENT_DIR / CONFIG_NAME).is_file():
        return own
    if not latents:
        raise InputError(policy_dir / CONFIG_NAME, "latent-conditioned policy without options.latents")
    return resolve_saved_path(latents, policy_dir)
