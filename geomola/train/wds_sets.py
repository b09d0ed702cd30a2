"""What each trainer reads, for webdataset exports: the random-access sets to export, the streams to train on.

`training_sets(kind, cfg, ds)` builds the train/val samplers exactly as `geomola pretrain` /
`geomola train-policy` build them from a converted dataset (the policy's without augmentation,
which `KeyposeAugment` redoes at read time); `geomola export webdataset` writes their samples.
`*_spec(cfg)` names the config values that decide those samples; the export records them and a
trainer given an export checks them (`check_spec`), so a run cannot silently train on windows of
another size or another split. `shard_streams` gives a trainer the export's train/val streams.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Mapping
from typing import Any

from torch.utils.data import Dataset as TorchDataset

from geomola.data.sampling import split_episodes
from geomola.data.wds_input import ExportedDataset, ShardSamples
from geomola.errors import ConfigError
from geomola.train import distributed as dist

KINDS = ("pretrain", "policy")
Sets = tuple[TorchDataset, TorchDataset | None, dict[str, Any]]


# --- specs ----------------------------------------------------------------------------------------


def pretrain_spec(cfg: Any) -> dict[str, Any]:
    """The pretrain config values that decide the exported windows (after `fill_from_dataset`)."""
    m = cfg.latent_config()
    return {"cameras": list(m.cameras), "image_size": list(m.image_size), "window": int(m.window),
            "stride": int(cfg.options.stride), "val_episodes": cfg.data.val_episodes, "val_seed": cfg.data.val_seed}


def codebook_id(run: Any | None) -> str | None:
    """A short fingerprint of a pretraining run's codebook (None without latents): where it lives does not matter."""
    if run is None:
        return None
    return hashlib.sha256(run.model.nsvq.codebook.detach().cpu().float().numpy().tobytes()).hexdigest()[:16]


def policy_spec(cfg: Any, run: Any | None) -> dict[str, Any]:
    """The policy config values (after `fill_from_dataset`) and latent run that decide the exported samples."""
    m = cfg.model
    return {"cameras": list(cfg.options.cameras or []), "image_size": int(m.image_size), "mode": m.mode,
            "horizon": int(m.horizon), "history": int(m.history), "dense_stride": int(cfg.options.dense_stride),
            "val_episodes": cfg.data.val_episodes,
            "val_seed": cfg.data.val_seed, "latents": codebook_id(run)}


def check_spec(index: Mapping[str, Any], spec: Mapping[str, Any], where: str) -> None:
    """ConfigError when an export's recorded sampler spec differs from the trainer's `spec`."""
    saved = index.get("options", {}).get("sampler", {})
    diff = {k: (saved.get(k), v) for k, v in spec.items() if k in saved and saved[k] != v}
    if diff:
        text = ", ".join(f"{k}: export {a!r} vs run {b!r}" for k, (a, b) in diff.items())
        raise ConfigError(f"{where}: was exported with other sampler settings ({text}); re-export or match the config")


# --- the random-access sets an export writes ----------------------------------------------------------


def pretrain_sets(cfg: Any, ds: Any) -> Sets:
    """Stage-latents frame windows of `geomola pretrain` (train and held-out episodes) and their spec.

    The VAE stage reads the current frame of each window (`rgb_past[:, -1]`), so the same export
    serves both stages.
    """
    from geomola.data.windows import FrameWindowDataset
    from geomola.train.pretrain import fill_from_dataset

    cfg = fill_from_dataset(cfg, ds)
    m = cfg.latent_config()
    train_eps, val_eps = split_episodes(len(ds), cfg.data.val_episodes, cfg.data.val_seed)

    def windows(episodes: list[int]) -> FrameWindowDataset:
        return FrameWindowDataset(ds, episodes, window=m.window, cameras=list(m.cameras),
                                  image_size=tuple(m.image_size), stride=cfg.options.stride)

    return windows(train_eps), (windows(val_eps) if val_eps else None), pretrain_spec(cfg)


def policy_sets(cfg: Any, ds: Any, latents: str | None = None) -> Sets:
    """Keypose samples of `geomola train-policy` (with their motion-latent codes), un-augmented, and their spec."""
    from geomola.train import policy as p

    latents = None if cfg.model.no_latents else (latents or cfg.options.latents)
    if latents is None and not cfg.model.no_latents:
        raise ConfigError("the latent-conditioned policy's samples need --latents RUN (or pass --no-latents)")
    run = p.load_latent_run(latents) if latents is not None else None
    cfg = p.fill_from_dataset(cfg, ds, run)
    train_eps, val_eps = split_episodes(len(ds), cfg.data.val_episodes, cfg.data.val_seed)
    train = p.sample_dataset(cfg, ds, train_eps, augment=False)
    val = p.sample_dataset(cfg, ds, val_eps, augment=False, keyframes_only=True) if val_eps else None
    if run is not None:
        codes = p.latent_codes(run, ds, sorted(set(train_eps) | set(val_eps)))
        train = p.WithLatentCodes(train, codes)
        val = p.WithLatentCodes(val, codes) if val is not None else None
    return train, val, policy_spec(cfg, run)


def training_sets(kind: str, cfg: Any, ds: Any, latents: str | None = None) -> Sets:
    """(train, val, spec) of `kind` ('pretrain' or 'policy') for config `cfg` over converted dataset `ds`."""
    if kind == "pretrain":
        return pretrain_sets(cfg, ds)
    if kind == "policy":
        return policy_sets(cfg, ds, latents)
    raise ConfigError(f"--for must be one of {KINDS}, got {kind!r}")


# --- the streams a trainer reads from an export ------------------------------------------------------


def shard_streams(ds: ExportedDataset, batch_size: int, seed: int = 0,
                  transform: Callable[..., dict] | None = None) -> tuple[ShardSamples, ShardSamples | None]:
    """The export's train stream (global `batch_size` split over the DDP ranks, resampled to equal
    steps) and its val split read once (None when the export has none)."""
    world = dist.world_size()
    if batch_size % world:
        raise ConfigError(f"batch size {batch_size} is not divisible by the {world} DDP processes")
    train = ShardSamples(ds.data, "train", batch_size=batch_size // world, seed=seed, transform=transform)
    has_val = "val" in ds.index.get("splits", {})
    val = ShardSamples(ds.data, "val", resample=False, shuffle_buffer=0) if has_val else None
    return train, val


def policy_streams(cfg: Any, ds: ExportedDataset) -> tuple[ShardSamples, ShardSamples | None]:
    """`shard_streams` for the policy, with its rescale-and-crop augmentation when `options.augment`."""
    from geomola.data.wds_augment import KeyposeAugment

    augment = None
    if cfg.options.augment:
        texts = {i: rec.instructions for i, rec in enumerate(ds.episodes)}
        augment = KeyposeAugment(texts, seed=0, scale_range=tuple(cfg.options.scale_range))
    return shard_streams(ds, cfg.train.batch_size, cfg.train.seed, augment)


def pretrain_streams(ds: ExportedDataset, train: Any, n_eval: int) -> tuple[ShardSamples, TorchDataset, TorchDataset | None]:
    """For one pretraining stage with loop settings `train`: the export's train stream, and the first
    `n_eval` train and val windows in memory (for calibration and metrics that index samples)."""
    stream, val = shard_streams(ds, train.batch_size, train.seed)
    return stream, stream.head(n_eval), (val.head(n_eval) if val is not None else None)
