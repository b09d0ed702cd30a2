"""What both diffusion models share: the sinusoidal timestep embedding and the diffusers scheduler factory."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler

from geomola.errors import ConfigError


def timestep_embedding(k: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding (B, dim) of diffusion steps k (B,): [cos, sin] of k * 10000^(-i/half), zero-padded
    for odd dim. One order for every denoiser (the policy's and the future-prediction ones), as DiT does."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=k.device, dtype=torch.float32) / half)
    ang = k.float()[:, None] * freqs[None]
    return F.pad(torch.cat([ang.cos(), ang.sin()], dim=1), (0, dim % 2))


def make_scheduler(
    kind: str,
    train_steps: int,
    beta_schedule: str,
    beta_start: float,
    beta_end: float,
    prediction_type: str = "epsilon",
    clip_sample: bool = False,
) -> DDPMScheduler | DDIMScheduler:
    """A diffusers DDPM ("ddpm") or DDIM ("ddim") scheduler over the given betas and prediction type."""
    common = dict(
        num_train_timesteps=train_steps,
        beta_schedule=beta_schedule,
        beta_start=beta_start,
        beta_end=beta_end,
        prediction_type=prediction_type,
        clip_sample=clip_sample,
    )
    if kind == "ddpm":
        return DDPMScheduler(**common)
    if kind == "ddim":
        return DDIMScheduler(**common)
    raise ConfigError(f"unknown sampler {kind!r}; use 'ddpm' or 'ddim'")
