"""What a trainer reads from a webdataset export: the train/val streams, split over the DDP ranks.

The sets an export writes and the spec it records are `geomola.runs.sample_spec`'s.
"""

from __future__ import annotations

from collections.abc import Callable

from torch.utils.data import Dataset as TorchDataset

from geomola.data.wds_augment import KeyposeAugment
from geomola.data.wds_input import ShardSamples
from geomola.data.wds_meta import ExportedDataset
from geomola.errors import ConfigError
from geomola.runs.config import TrainConfig
from geomola.runs.policy_config import PolicyRunConfig
from geomola.train import distributed as dist

# --- the streams a trainer reads from an export ------------------------------------------------------


def shard_streams(
    ds: ExportedDataset, batch_size: int, seed: int = 0, transform: Callable[..., dict] | None = None
) -> tuple[ShardSamples, ShardSamples | None]:
    """The export's train stream (global `batch_size` split over the DDP ranks, resampled to equal
    steps) and its val split read once (None when the export has none)."""
    world = dist.world_size()
    if batch_size % world:
        raise ConfigError(f"batch size {batch_size} is not divisible by the {world} DDP processes")
    train = ShardSamples(ds.data, "train", batch_size=batch_size // world, seed=seed, transform=transform)
    has_val = "val" in ds.index.get("splits", {})
    val = ShardSamples(ds.data, "val", resample=False, shuffle_buffer=0) if has_val else None
    return train, val


def policy_streams(cfg: PolicyRunConfig, ds: ExportedDataset) -> tuple[ShardSamples, ShardSamples | None]:
    """`shard_streams` for the policy, with its rescale-and-crop augmentation when `options.augment`."""
    augment = None
    if cfg.options.augment:
        texts = {i: rec.instructions for i, rec in enumerate(ds.episodes)}
        augment = KeyposeAugment(texts, seed=0, scale_range=tuple(cfg.options.scale_range))
    return shard_streams(ds, cfg.train.batch_size, cfg.train.seed, augment)


def pretrain_streams(
    ds: ExportedDataset, train: TrainConfig, n_eval: int
) -> tuple[ShardSamples, TorchDataset, TorchDataset | None]:
    """For one pretraining stage with loop settings `train`: the export's train stream, and the first
    `n_eval` train and val windows in memory (for calibration and metrics that index samples)."""
    stream, val = shard_streams(ds, train.batch_size, train.seed)
    return stream, stream.head(n_eval), (val.head(n_eval) if val is not None else None)
