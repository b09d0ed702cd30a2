"""The sample sets each run kind trains on, built by one function per kind for the trainers, the
evaluator and the webdataset exporter alike, plus the dataset-derived model fields they need.

`pretrain_sets(cfg, ds)` gives stage latents' frame windows (the VAE stage reads their current
frame), over one dataset or a `DatasetUnion` of several (`pretrain --data A --data B`);
`policy_sets(cfg, ds, run, augment)` gives the policy's keypose samples with their motion-latent
codes. Both split episodes with the run's seeded `data` section (pretraining: in each dataset).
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
from geomola.data.union import DatasetUnion, dataset_parts, scene_bounds_of
from geomola.data.wds_meta import ExportedDataset
from geomola.data.windows import FrameWindowDataset
from geomola.errors import ConfigError
from geomola.models.pointmap_coding import range_box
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
PretrainData = Dataset | ExportedDataset | DatasetUnion


def pretrain_split(cfg: PretrainConfig, ds: PretrainData) -> Split:
    """(train, held-out) episodes of a pretraining run: the seeded split of each dataset on its own
    (`data.val_episodes` a fraction of each, or a count from each), numbered as in the union."""
    parts = dataset_parts(ds)
    train, val, offset = [], [], 0
    for part in parts:
        try:
            t, v = run_split(cfg, len(part))
        except ConfigError as exc:  # name the dataset that cannot be split so
            raise (ConfigError(f"{part.path}: {exc}") if len(parts) > 1 else exc) from None
        train += [offset + e for e in t]
        val += [offset + e for e in v]
        offset += len(part)
    return train, val


def _sentence_dim(ds: Dataset | ExportedDataset) -> int | None:
    """Size of the sentence embeddings a dataset stores (None: none)."""
    lang = ds.episode(0).lang_embedding
    return None if lang is None else int(np.asarray(lang).shape[-1])


def check_parts_agree(parts: list, cams: tuple[str, ...]) -> None:
    """ConfigError naming the first dataset that lacks a camera used, or differs from the first one in
    what pretraining windows carry: the number of arms, the size of stored sentence embeddings."""
    for part in parts:
        missing = [c for c in cams if c not in part.camera_names]
        if missing:
            why = "set model.cameras" + ("; every dataset needs the cameras used" if len(parts) > 1 else "")
            raise ConfigError(f"{part.path}: no camera {missing}; the dataset has {part.camera_names} ({why})")
    first = parts[0]
    for part in parts[1:]:
        if part.manifest.n_arms != first.manifest.n_arms:
            raise ConfigError(
                f"{part.path}: {part.manifest.n_arms} arm(s), {first.path} has {first.manifest.n_arms} "
                "(windows of several datasets need the same state size)"
            )
    dims = [(p, _sentence_dim(p)) for p in parts]
    ref = next(((p, d) for p, d in dims if d is not None), None)
    for part, dim in dims:
        if dim is not None and dim != ref[1]:
            raise ConfigError(f"{part.path}: {dim}-d sentence embeddings, {ref[0].path} stores {ref[1]}-d ones")


def fill_pretrain_from_dataset(cfg: PretrainConfig, ds: PretrainData) -> PretrainConfig:
    """Model fields that come from the data: cameras, scene bounds (over all datasets of a union), the
    text encoder's inputs; a union's datasets must agree on what the windows carry (`check_parts_agree`)."""
    m = cfg.latent_config()
    parts = dataset_parts(ds)
    cams = tuple(m.cameras) or (parts[0].camera_names[0],)
    check_parts_agree(parts, cams)
    b = scene_bounds_of(ds)
    dims = [_sentence_dim(p) for p in parts]
    text = m.text
    text.kind = resolve_text_kind(text, all(d is not None for d in dims))  # auto: stored only when all have them
    if text.kind == "stored":
        lacking = next((p for p, d in zip(parts, dims) if d is None), None)
        if lacking is not None:
            raise ConfigError(f"{lacking.path}: text encoder 'stored' but the dataset stores no sentence embeddings")
        text.stored_dim = int(dims[0])
    if text.kind == "builtin" and not text.vocab:
        text.vocab = WordTokenizer.from_texts(
            [s for e in ds.episodes for s in (list(e.instructions) or [e.task])]
        ).vocab()
    m.cameras = cams
    m.bounds_lo, m.bounds_hi = tuple(float(v) for v in b.lo), tuple(float(v) for v in b.hi)
    if m.pointmap_input == "range":
        m.range_lo, m.range_hi = _range_box(parts, cams, m)
    return cfg.model_copy(update={"model": m})


def _range_box(parts: list, cams: Sequence[str], m: LatentModelConfig) -> tuple[float, float]:
    """The range box of `pointmap_input` "range": from the cameras' centres over the scene box, or
    the one a webdataset export recorded (it keeps no camera poses)."""
    export = next((p for p in parts if isinstance(p, ExportedDataset)), None)
    if export is None:
        return range_box(camera_centres(parts, cams), m.bounds_lo, m.bounds_hi)
    box = export.index.get("options", {}).get("sampler", {}).get("range_box")
    if box is None:
        raise ConfigError(
            f"{export.path}: was exported without rays and a range box, which model.pointmap_input 'range' needs: "
            "re-export with this config, or set model.pointmap_input=xyz"
        )
    return float(box[0]), float(box[1])


def camera_centres(parts: list, cams: Sequence[str]) -> np.ndarray:
    """Centres (N, 3) of `cams` over every frame of every episode of the converted datasets `parts`
    (a moving camera's too)."""
    centres = []
    for part in parts:
        for e in range(len(part)):
            ep = part.episode(e)
            centres += [np.asarray(ep.extrinsics(cam), np.float64)[:, :3, 3] for cam in cams]
    return np.concatenate(centres)


def frame_windows(
    ds: Dataset | DatasetUnion,
    episodes: Sequence[int],
    m: LatentModelConfig,
    window: int,
    stride: int = 1,
    future: str = "stride",
    current_only: bool = False,
) -> FrameWindowDataset:
    """Frame windows of `episodes` at the model's image size, with a camera axis, pointmaps normalised
    by the model's scene box (a union's is over all its datasets), and the pixels' rays where the
    pointmap VAE encodes ranges; current_only: each item's pixels are its current frame's alone."""
    return FrameWindowDataset(
        ds,
        episodes,
        window=window,
        cameras=list(m.cameras),
        image_size=tuple(m.image_size),
        stride=stride,
        future=future,
        bounds=(m.bounds_lo, m.bounds_hi),
        rays=m.pointmap_input == "range",
        current_only=current_only,
    )


def pretrain_sets(
    cfg: PretrainConfig, ds: Dataset | DatasetUnion, split: Split | None = None
) -> tuple[FrameWindowDataset, FrameWindowDataset | None]:
    """Stage-latents frame windows (options.stride and options.future) of the train and held-out episodes
    of a config filled from `ds` (`split` defaults to the run's own, `pretrain_split`)."""
    m, opts = cfg.latent_config(), cfg.options
    train_eps, val_eps = split if split is not None else pretrain_split(cfg, ds)
    train = frame_windows(ds, train_eps, m, m.window, opts.stride, opts.future)
    return train, (frame_windows(ds, val_eps, m, m.window, opts.stride, opts.future) if val_eps else None)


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
        lang_dim=int(np.asarray(lang).shape[-1]) if (lang is not None and cfg.model.sentence_dim) else 0,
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
