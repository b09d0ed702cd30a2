"""The config of a `geomola pretrain` run (kind "pretrain"): the typed model section and the stage options."""

from __future__ import annotations

import copy
from typing import Literal

from pydantic import Field, field_validator

from geomola.errors import ConfigError
from geomola.models.motion_pixels import MOVING_THRESHOLD_M
from geomola.models.pretrain_presets import LatentModelConfig, check_latent_config
from geomola.runs.config import DataConfig, OptimConfig, RunConfig, Section, TrainConfig

PRETRAIN_KIND = "pretrain"


class PretrainOptions(Section):
    """Pretraining choices outside the model shapes."""

    init_vae: str | None = Field(
        None, description="diffusers VAE folder (e.g. Stable Video Diffusion's) to start the RGB VAE from"
    )
    rgb_vae_steps: int | None = Field(
        None, ge=0, description="RGB VAE steps (default: vae_train.steps, or 0 = as loaded with init_vae)"
    )
    vae_augment: bool = Field(
        False,
        description="train the VAEs on randomly zoomed/shifted/flipped frames (and moved pointmap values), "
        "so few episodes are not memorised",
    )
    cache_latents: bool = Field(False, description="encode every frame once with the frozen VAEs for stage latents")
    vae_run: str | None = Field(None, description="run folder whose vae/ to use in stage latents (default: this run's)")
    stride: int = Field(
        1, ge=1, description="frames between consecutive window frames (the past; the future too with future=stride)"
    )
    future: Literal["stride", "keypose"] = Field(
        "stride",
        description="future frames: 'stride' = the next w at the stride, 'keypose' = w spread up to the next keypose",
    )
    calib_frames: int = Field(512, gt=0, description="frames used to measure the latent shift/scale")
    eval_windows: int = Field(32, gt=0, description="windows per split in the future-prediction evaluation")
    eval_batch: int = Field(8, gt=0)
    eval_steps: int | None = Field(None, gt=0, description="DDPM steps when sampling for evaluation (default: model's)")
    moving_threshold_m: float = Field(
        MOVING_THRESHOLD_M,
        gt=0,
        description="true displacement (m) above which a future pixel counts as moving in the evaluation",
    )
    max_threads: int | None = Field(
        None,
        ge=1,
        description="the most torch threads `pretrain` picks by default (--threads and OMP_NUM_THREADS "
        "override): models too small for a second thread to speed their steps up",
    )


class PretrainDataConfig(DataConfig):
    """The datasets of a pretraining run: `path` and any `more_paths` (`pretrain --data A --data B`), all
    learnt from (frames only: datasets without a policy's labels are fine); held out per dataset."""

    more_paths: list[str] = Field(
        default_factory=list, description="further converted datasets whose windows pretraining also trains on"
    )

    def all_paths(self) -> list[str]:
        """Every dataset of the run, the first one (`path`) first."""
        return [p for p in [self.path, *self.more_paths] if p is not None]


class PretrainConfig(RunConfig):
    """Root config of `geomola pretrain`: `optim`/`train` drive stage latents, `vae_*` the VAEs."""

    kind: str = PRETRAIN_KIND
    model: LatentModelConfig = Field(default_factory=LatentModelConfig)
    data: PretrainDataConfig = Field(default_factory=PretrainDataConfig)
    vae_optim: OptimConfig = Field(default_factory=lambda: OptimConfig(lr=1e-4))
    vae_train: TrainConfig = Field(default_factory=lambda: TrainConfig(steps=20000))
    options: PretrainOptions = Field(default_factory=PretrainOptions)

    @field_validator("data", mode="before")
    @classmethod
    def _widen_data(cls, value: object) -> object:
        """Take a common `DataConfig` (the presets' sections) as the pretraining data section."""
        return value.model_dump() if isinstance(value, DataConfig) else value

    @field_validator("model")
    @classmethod
    def _check_model(cls, value: LatentModelConfig) -> LatentModelConfig:
        """Refuse model shapes that cannot be built (branches, patch and latent-grid sizes)."""
        try:
            check_latent_config(value)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return value

    def latent_config(self) -> LatentModelConfig:
        """A copy of the model section (callers may change it without touching the config)."""
        return copy.deepcopy(self.model)
