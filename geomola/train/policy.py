"""`geomola train-policy`: the latent-conditioned 3D diffusion policy on the shared Trainer.

The run config (kind "policy") holds the model section (`PolicyConfig`, filled from the dataset:
cameras, arms, workspace bounds; and from the pretraining run: code positions, code size,
codebook size) and the options (which pretraining run, cameras, augmentation), so evaluation
and `geomola.Policy.load` need no flag repeated. Motion-latent codes of every observed frame are
computed once with the pretraining run's frozen encoder and codebook (cached in that run folder
by `geomola.eval.inspect_codes.assignments`), and the codebook itself is copied into the policy.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import Field
from torch.utils.data import Dataset as TorchDataset

from geomola.data.keypose_samples import KeyposeSampleDataset
from geomola.errors import ConfigError
from geomola.models.policy import Policy3D
from geomola.models.policy_presets import PRESETS, PolicyConfig, preset
from geomola.train.config import RunConfig, Section, register_preset
from geomola.train.presets import common_sections

POLICY_KIND = "policy"


class PolicyOptions(Section):
    """What the policy trains on: the pretraining run of the latents, cameras, augmentation."""

    latents: str | None = Field(None, description="pretraining run folder (motion latents); None with model.no_latents")
    cameras: list[str] | None = Field(None, description="camera names (default: the dataset's first n_cameras)")
    augment: bool = Field(True, description="random rescale-and-crop of RGB and pointmap together")
    scale_range: tuple[float, float] = (0.75, 1.25)
    dense_stride: int = Field(0, ge=0, description="also observe every N-th frame between keyposes (0: keyframes only, as 3D Diffuser Actor)")
    eval_sampler: str = Field("ddim", description="default sampler of `geomola evaluate`: ddpm or ddim")
    eval_steps: int | None = Field(10, description="default sampling steps of `geomola evaluate` (None: all)")


class PolicyRunConfig(RunConfig):
    """Root config of a policy run."""

    kind: str = POLICY_KIND
    model: PolicyConfig = Field(default_factory=lambda: preset("tiny"))
    options: PolicyOptions = Field(default_factory=PolicyOptions)


# policy-only changes to the shared optimiser settings: on the 10-demo ALOHA fit (issue 14) cosine
# decay took the median error at the fixed keyposes from 0.10-0.38 cm to 0.02-0.07 cm
POLICY_OPTIM: dict[str, dict[str, Any]] = {"tiny": {"schedule": "cosine"}}


def _factory(name: str) -> Callable[[], PolicyRunConfig]:
    def make() -> PolicyRunConfig:
        sections = common_sections(name)
        sections["optim"] = sections["optim"].model_copy(update=POLICY_OPTIM.get(name, {}))
        return PolicyRunConfig(kind=POLICY_KIND, preset=name, **sections, model=preset(name))

    return make


for _name in PRESETS:
    register_preset(POLICY_KIND, _name, _factory(_name))


# ----------------------------------------------------------------------------- data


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


def policy_cameras(cfg: PolicyRunConfig, ds: Any) -> list[str]:
    """The cameras the policy reads: options.cameras, or the dataset's first model.n_cameras."""
    cams = list(cfg.options.cameras or ds.camera_names[: cfg.model.n_cameras])
    missing = [c for c in cams if c not in ds.camera_names]
    if missing:
        raise ConfigError(f"{ds.path}: no camera {missing}; the dataset has {ds.camera_names}")
    return cams


def sample_dataset(cfg: PolicyRunConfig, ds: Any, episodes: Sequence[int], augment: bool,
                   keyframes_only: bool = False) -> KeyposeSampleDataset:
    """Keypose samples of `episodes` as the run's model and options describe them (keyframes_only:
    without the dense in-between observations, so that held-out figures compare across runs)."""
    m = cfg.model
    dense = 0 if keyframes_only else cfg.options.dense_stride
    return KeyposeSampleDataset(
        ds, episodes, mode=m.mode, horizon=m.horizon, history=m.history, dense_stride=dense,
        cameras=policy_cameras(cfg, ds),
        image_size=m.image_size, augment=augment, scale_range=tuple(cfg.options.scale_range),
    )


def load_latent_run(path: str | Path, device: str | torch.device | None = None) -> Any:
    """The frozen pretraining run (encoder + codebook) at its latest checkpoint."""
    from geomola.eval.inspect_codes import load_run

    return load_run(path, device=device)


def latent_codes(run: Any, ds: Any, episodes: Sequence[int], show_progress: bool = True) -> dict[int, np.ndarray]:
    """Hard codes (length, n_s) of every frame of `episodes`, cached in the pretraining run folder."""
    from geomola.eval.inspect_codes import assignments

    codes, _, _ = assignments(run, ds, list(episodes), show_progress=show_progress)
    return codes


def fill_from_dataset(cfg: PolicyRunConfig, ds: Any, run: Any | None) -> PolicyRunConfig:
    """Model fields that come from the data (cameras, arms, bounds, sentence embeddings) and the latent run."""
    cams = policy_cameras(cfg, ds)
    b = ds.statistics.workspace_bounds
    lang = ds.episode(0).lang_embedding
    changes: dict[str, Any] = dict(
        n_cameras=len(cams), n_arms=int(ds.manifest.n_arms),
        workspace_lo=[float(v) for v in b.lo], workspace_hi=[float(v) for v in b.hi],
        lang_dim=int(np.asarray(lang).shape[-1]) if (lang is not None and cfg.model.lang_dim) else 0,
    )
    if run is not None:
        codebook = run.model.nsvq.codebook
        changes.update(n_latents=int(run.positions), latent_dim=int(codebook.shape[1]),
                       codebook_size=int(codebook.shape[0]))
    model = cfg.model.replace(**changes)
    options = cfg.options.model_copy(update={"cameras": cams})
    return cfg.model_copy(update={"model": model, "options": options})


def build_policy(cfg: PolicyRunConfig) -> Policy3D:
    """A fresh policy of the run's model section."""
    return Policy3D(cfg.model)


# ----------------------------------------------------------------------------- entry point


def run_train_policy(cfg: PolicyRunConfig, data_path: str | Path, out: str | Path,
                     latents: str | Path | None = None, resume: bool = False,
                     log: Callable[[str], None] = print) -> dict[str, Any]:
    """Train the policy on the dataset at data_path into the run folder out; returns the last metrics."""
    import geomola
    from geomola.data.sampling import split_episodes
    from geomola.data.wds_input import is_webdataset_path, open_export
    from geomola.train import Trainer, init_distributed

    out = Path(out)
    init_distributed(cfg.train.device)
    wds = is_webdataset_path(str(data_path))  # webdataset shards of `geomola export webdataset --for policy`
    ds = open_export(str(data_path)) if wds else geomola.open_dataset(data_path)
    latents = latents if latents is not None else cfg.options.latents
    if cfg.model.no_latents:
        latents = None
    elif latents is None:
        raise ConfigError("the latent-conditioned policy needs --latents RUN (or pass --no-latents)")
    run = load_latent_run(latents) if latents is not None else None
    cfg = cfg.model_copy(update={
        "data": cfg.data.model_copy(update={"path": str(data_path)}),
        "options": cfg.options.model_copy(update={"latents": None if latents is None else str(Path(latents).resolve())}),
    })
    cfg = fill_from_dataset(cfg, ds, run)
    train_eps, val_eps = split_episodes(len(ds), cfg.data.val_episodes, cfg.data.val_seed)
    if wds:  # the samples (and their latent codes) were fixed at export: check they are this run's
        from geomola.train.wds_sets import check_spec, policy_spec, policy_streams

        check_spec(ds.index, policy_spec(cfg, run), str(data_path))
        train_set, val_set = policy_streams(cfg, ds)
    else:
        train_set = sample_dataset(cfg, ds, train_eps, augment=cfg.options.augment)
        val_set = sample_dataset(cfg, ds, val_eps, augment=False, keyframes_only=True) if val_eps else None
    policy = build_policy(cfg)
    if run is not None:
        policy.set_codebook(run.model.nsvq.codebook)
        if not wds:
            codes = latent_codes(run, ds, sorted(set(train_eps) | set(val_eps)))
            train_set = WithLatentCodes(train_set, codes)
            val_set = WithLatentCodes(val_set, codes) if val_set is not None else None
        del run
    log(f"policy: {len(train_set)} training samples from {len(train_eps)} episodes, "
        f"{0 if val_set is None else len(val_set)} validation samples; "
        f"{'no latents' if cfg.model.no_latents else 'latents from ' + str(cfg.options.latents)}")

    def loss_fn(batch: dict, step: int):
        return policy.loss(batch)

    trainer = Trainer({"policy": policy}, loss_fn, train_set, cfg, out, val_set=val_set, resume=resume)
    result = trainer.fit()
    return {"step": result.step, "train": result.last_train, "val": result.last_val}
