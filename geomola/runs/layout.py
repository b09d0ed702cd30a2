"""Names of the files and folders inside run folders, and how paths saved in a config are read back.

Pretraining run::

    RUN/config.yaml                  effective pretrain config (model fields filled from the dataset)
    RUN/vae_rgb/, RUN/vae_pointmap/  Trainer runs of the two VAEs (checkpoints, metrics.jsonl)
    RUN/vae/{rgb,pointmap}/          the frozen VAEs in diffusers format + latent shift/scale
    RUN/vae/metrics.json             pointmap error in mm (median, p90) and RGB PSNR, train / held out
    RUN/latent_cache/                cached VAE latents (--cache-latents)
    RUN/latents/                     Trainer run of the motion-latent model (config.yaml, checkpoints/)
    RUN/latents/eval.json            future prediction vs copy-last-frame (raw, through the VAE), over
                                     all and moving pixels, train / held-out windows
    RUN/inspect/codes-<key>.npz      cached code assignments of a dataset (see geomola.runs.codes)

Policy run::

    POLICY/config.yaml               effective policy config
    POLICY/checkpoints/step-N/       policy weights (safetensors) and optimiser/RNG state
    POLICY/latent_run/               the frozen pretraining run it was trained with, copied: its
                                     latents/config.yaml, latest latents checkpoint and the VAEs
                                     the encoder reads, so the folder rebuilds itself alone

Paths inside a saved config are stored absolute (resolved when written); `resolve_saved_path`
also accepts a path relative to the run folder.
"""

from __future__ import annotations

from pathlib import Path

CONFIG_NAME = "config.yaml"
VAE_DIR, CACHE_DIR, LATENT_DIR = "vae", "latent_cache", "latents"
INSPECT_DIR = "inspect"
POLICY_LATENT_DIR = "latent_run"


def resolve_saved_path(path: str | Path, run_dir: str | Path) -> Path:
    """A path read from a run's config: absolute as stored, or relative to the run folder."""
    p = Path(path).expanduser()
    return p if p.is_absolute() else Path(run_dir) / p


def stored_path(path: str | Path | None) -> str | None:
    """A path as a config stores it: an existing local path resolved to an absolute one; anything
    else (None, a URL, a shard pattern) as given."""
    if path is None:
        return None
    p = Path(path).expanduser()
    return str(p.resolve()) if p.exists() else str(path)
