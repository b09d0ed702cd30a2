"""The sample sets each run kind trains on, built by one function per kind for the trainers, the
evaluator and the webdataset exporter alike, plus the dataset-derived model fields they need.

`pretrain_sets(cfg, ds)` gives stage latents' frame windows (the VAE stage reads their current
frame); `policy_sets(cfg, ds, run, augment)` gives the policy's keypose samples with their
motion-latent codes. Both split episodes with the run's seeded `data` section.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset

from geomola.data.dataset import Dataset
from geomola.data.keypose_samples import KeyposeSampleDataset
from geomola.data.sampling import split_episodes
from geomola.data.wds_meta import ExportedDataset
from geomola.data.windows import FrameWindowDataset
from geomola.errors import ConfigError
from geomola.models.pretrain_presets import LatentModelConfig
from geomola.models.text import WordTokenizer, resolve_text_kind
from geomola.runs.codes import assignments
from geomola.runs.latent_run import LoadedRun
from geomola.runs.policy_config import PolicyRunConfig
from geomola.runs.pretrain_config import PretrainConfig

Split = tuple[list[int], list[int]]


def run_split(cfg: PretrainConfig | PolicyRunConfig, n_episodes: int) -> Split:
    """(train, held-out) episode indices by the run's seeded split."""
    return split_episodes(n_episodes, cfg.data.val_episodes, cfg.data.val_seed)


# ----------------------------------------------------------------------------- pretraining
def fill_pretrain_from_dataset(cfg: PretrainConfig, ds: Dataset | ExportedDataset) -> PretrainConfig:
    """Model fields that come from the data: cameras, scene bounds, the text encoder's inputs."""
    m = cfg.latent_config()
    cams = tuple(m.cameras) or (ds.camera_names[0],)
    missing = [c for c in cams if c not in ds.camera_names]
    if missing:
        raise ConfigError(f"{ds.path}: no camera {missing}; the dataset has {ds.camera_names} (set model.cameras)")
    b = ds.statistics.scene_bounds
    lang = ds.episode(0).lang_embedding
    text = m.text
    text.kind = resolve_text_kind(text, lang is not None)
    if text.kind == "stored":
        if lang is None:
            raise ConfigError(f"{ds.path}: text encoder 'stored' but the dataset stores no sentence embeddings")
        text.stored_dim = int(np.asarray(lang).shape[-1])
    if text.kind == "builtin" and not text.vocab:
        text.vocab = WordTokenizer.from_texts(
            [s for e in ds.episodes for s in (list(e.instructions) or [e.task])]
        ).vocab()
    m.cameras = cams
    m.bounds_lo, m.bounds_hi = tuple(float(v) for v in b.lo), tuple(float(v) for v in b.hi)
    return cfg.model_copy(update={"model": m})


def frame_windows(
    ds: Dataset, episodes: Sequence[int], m: LatentModelConfig, window: int, stride: int
) -> FrameWindowDataset:
    """Frame windows of `episodes` at the model's image size, with a camera axis."""
    return FrameWindowDataset(
        ds, episodes, window=window, cameras=list(m.cameras), image_size=tuple(m.image_size), stride=stride
    )


def pretrain_sets(
    cfg: PretrainConfig, ds: Dataset, split: Split | None = None
) -> tuple[FrameWindowDataset, FrameWindowDataset | None]:
    """Stage-latents frame windows (w frames, options.stride apart) of the train and held-out episodes
    of a config filled from `ds` (`split` defaults to the run's own)."""
    m = cfg.latent_config()
    train_eps, val_eps = split if split is not None else run_split(cfg, len(ds))
    train = frame_windows(ds, train_eps, m, m.window, cfg.options.stride)
    return train, (frame_windows(ds, val_eps, m, m.window, cfg.options.stride) if val_eps else None)


# ----------------------------------------------------------------------------- policy
class WithLatentCodes(TorchDataset):
    """Adds `latent_codes` (n_s,) int64 of each sample's observed frame to a KeyposeSampleDataset."""

    def __init__(self, samples: KeyposeSampleDataset, codes: dict[int, np.ndarray]):
        self.samples, self.codes = samples, codes
        missing = sorted({r.episode for r in samples.samples} - set(codes))
        if missing:
            raise ConfigError(f"no motion-latent codes for episodes {missing}")

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = self.samples[index]
        item["latent_codes"] = torch.as_tensor(self.codes[item["episode"]][item["frame"]], dtype=torch.long)
        return item


def policy_cameras(cfg: PolicyRunConfig, ds: Dataset | ExportedDataset) -> list[str]:
    """The cameras the policy reads: model.cameras, or the dataset's first model.n_cameras."""
    cams = list(cfg.model.cameras or ds.camera_names[: cfg.model.n_cameras])
    missing = [c for c in cams if c not in ds.camera_names]
    if missing:
        raise ConfigError(f"{ds.path}: no camera {missing}; the dataset has {ds.camera_names}")
    return cams


def sample_dataset(
    cfg: PolicyRunConfig, ds: Dataset, episodes: Sequence[int], augment: bool, keyframes_only: bool = False
) -> KeyposeSampleDataset:
    """Keypose samples of `episodes` as the run's model and options describe them (keyframes_only:
    without the dense in-between observations, so that held-out figures compare across runs)."""
    m = cfg.model
    dense = 0 if keyframes_only else cfg.options.dense_stride
    return KeyposeSampleDataset(
        ds,
        episodes,
        mode=m.mode,
        horizon=m.horizon,
        history=m.history,
        dense_stride=dense,
        cameras=policy_cameras(cfg, ds),
        image_size=m.image_size,
        augment=augment,
        scale_range=tuple(cfg.options.scale_range),
        cache_bytes=int(cfg.options.view_cache_mb * 2**20),
    )


def latent_codes(
    run: LoadedRun, ds: Dataset, episodes: Sequence[int], show_progress: bool = True
) -> dict[int, np.ndarray]:
    """Hard codes (length, n_s) of every frame of `episodes`, cached in the pretraining run folder."""
    codes, _, _ = assignments(run, ds, list(episodes), show_progress=show_progress)
    return codes


def fill_policy_from_dataset(
    cfg: PolicyRunConfig, ds: Dataset | ExportedDataset, run: LoadedRun | None
) -> PolicyRunConfig:
    """Model fields that come from the data (cameras, arms, bounds, sentence embeddings) and the latent run."""
    cams = policy_cameras(cfg, ds)
    b = ds.statistics.workspace_bounds
    lang = ds.episode(0).lang_embedding
    changes: dict[str, Any] = dict(
        n_cameras=len(cams),
        cameras=cams,
        n_arms=int(ds.manifest.n_arms),
        workspace_lo=[float(v) for v in b.lo],
        workspace_hi=[float(v) for v in b.hi],
        lang_dim=int(np.asarray(lang).shape[-1]) if (lang is not None and cfg.model.lang_dim) else 0,
    )
    if run is not None:
        codebook = run.model.nsvq.codebook
        changes.update(
            n_latents=int(run.positions), latent_dim=int(codebook.shape[1]), codebook_size=int(codebook.shape[0])
        )
    return cfg.model_copy(update={"model": cfg.model.replace(**changes)})


def policy_sets(
    cfg: PolicyRunConfig, ds: Dataset, run: LoadedRun | None, augment: bool, split: Split | None = None
) -> tuple[TorchDataset, TorchDataset | None]:
    """Keypose samples of the train and held-out episodes of a config filled from `ds` (the held-out
    ones keyframes-only and never augmented), with their motion-latent codes when `run` is given."""
    train_eps, val_eps = split if split is not None else run_split(cfg, len(ds))
    train: TorchDataset = sample_dataset(cfg, ds, train_eps, augment=augment)
    val: TorchDataset | None = sample_dataset(cfg, ds, val_eps, augment=False, keyframes_only=True) if val_eps else None
    if run is not None:
        codes = latent_codes(run, ds, sorted(set(train_eps) | set(val_eps)))
        train = WithLatentCodes(train, codes)
        val = WithLatentCodes(val, codes) if val is not None else None
    return train, val
