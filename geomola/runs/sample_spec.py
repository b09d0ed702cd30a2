"""What a webdataset export fixed of a run's samples: the sets it writes and the config values that
decide them.

`export_sets(kind, cfg, ds)` builds the train/val sets exactly as `geomola pretrain` /
`geomola train-policy` do (`geomola.runs.samples`; the policy's without augmentation, which
`KeyposeAugment` redoes at read time); `geomola export webdataset` writes their samples.
`*_spec(cfg)` names the config values that decide those samples; the export records them and a
trainer given an export checks them (`check_spec`), so a run cannot silently train on windows of
another size or another split.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Any

from torch.utils.data import Dataset as TorchDataset

from geomola.data.dataset import Dataset
from geomola.errors import ConfigError
from geomola.runs.latent_run import LoadedRun, load_run
from geomola.runs.policy_config import POLICY_KIND, PolicyRunConfig
from geomola.runs.pretrain_config import PRETRAIN_KIND, PretrainConfig
from geomola.runs.samples import fill_policy_from_dataset, fill_pretrain_from_dataset, policy_sets, pretrain_sets

KINDS = (PRETRAIN_KIND, POLICY_KIND)
Sets = tuple[TorchDataset, TorchDataset | None, dict[str, Any]]


def pretrain_spec(cfg: PretrainConfig) -> dict[str, Any]:
    """The pretrain config values that decide the exported windows (after `fill_pretrain_from_dataset`)."""
    m = cfg.latent_config()
    spec = {
        "cameras": list(m.cameras),
        "image_size": list(m.image_size),
        "window": int(m.window),
        "stride": int(cfg.options.stride),
        "future": cfg.options.future,
        "val_episodes": cfg.data.val_episodes,
        "val_seed": cfg.data.val_seed,
        "pointmap_input": m.pointmap_input,
    }
    if m.pointmap_input == "range":  # the samples carry rays; the box decodes the VAE's ranges
        spec["range_box"] = [float(m.range_lo), float(m.range_hi)]
    return spec


def codebook_id(run: LoadedRun | None) -> str | None:
    """A short fingerprint of a pretraining run's codebook (None without latents): where it lives does not matter."""
    if run is None:
        return None
    return hashlib.sha256(run.model.nsvq.codebook.detach().cpu().float().numpy().tobytes()).hexdigest()[:16]


def policy_spec(cfg: PolicyRunConfig, run: LoadedRun | None) -> dict[str, Any]:
    """The policy config values (after `fill_policy_from_dataset`) and latent run that decide the exported samples."""
    m = cfg.model
    return {
        "cameras": list(m.cameras or []),
        "image_size": int(m.image_size),
        "mode": m.mode,
        "horizon": int(m.horizon),
        "history": int(m.history),
        "dense_stride": int(cfg.options.dense_stride),
        "val_episodes": cfg.data.val_episodes,
        "val_seed": cfg.data.val_seed,
        "latents": codebook_id(run),
    }


def check_spec(index: Mapping[str, Any], spec: Mapping[str, Any], where: str) -> None:
    """ConfigError when an export's recorded sampler spec differs from the trainer's `spec`."""
    saved = index.get("options", {}).get("sampler", {})
    diff = {k: (saved.get(k), v) for k, v in spec.items() if k in saved and saved[k] != v}
    if diff:
        text = ", ".join(f"{k}: export {a!r} vs run {b!r}" for k, (a, b) in diff.items())
        raise ConfigError(f"{where}: was exported with other sampler settings ({text}); re-export or match the config")


def export_pretrain_sets(cfg: PretrainConfig, ds: Dataset) -> Sets:
    """Stage-latents frame windows of `geomola pretrain` (train and held-out episodes) and their spec.

    The VAE stage reads the current frame of each window (`rgb_past[:, -1]`), so the same export
    serves both stages.
    """
    cfg = fill_pretrain_from_dataset(cfg, ds)
    train, val = pretrain_sets(cfg, ds)
    return train, val, pretrain_spec(cfg)


def export_policy_sets(cfg: PolicyRunConfig, ds: Dataset, latents: str | None = None) -> Sets:
    """Keypose samples of `geomola train-policy` (with their motion-latent codes), un-augmented, and their spec."""
    latents = None if cfg.model.no_latents else (latents or cfg.options.latents)
    if latents is None and not cfg.model.no_latents:
        raise ConfigError("the latent-conditioned policy's samples need --latents RUN (or pass --no-latents)")
    run = load_run(latents) if latents is not None else None
    cfg = fill_policy_from_dataset(cfg, ds, run)
    train, val = policy_sets(cfg, ds, run, augment=False)
    return train, val, policy_spec(cfg, run)


def export_sets(kind: str, cfg: PretrainConfig | PolicyRunConfig, ds: Dataset, latents: str | None = None) -> Sets:
    """(train, val, spec) of `kind` ('pretrain' or 'policy') for config `cfg` over converted dataset `ds`."""
    if kind == PRETRAIN_KIND:
        return export_pretrain_sets(cfg, ds)
    if kind == POLICY_KIND:
        return export_policy_sets(cfg, ds, latents)
    raise ConfigError(f"--for must be one of {KINDS}, got {kind!r}")
