"""Conditional DDPM future prediction in VAE latent space: one branch per modality.

The denoiser eps_phi(h_k, k, h^{t-w+1:t}, z^t) is a DiT-style transformer over latent patches:
tokens of the w past frames and the w noisy future frames (each with spatial, frame and view
embeddings) plus the n_s code embeddings as tokens; the diffusion step and the mean code
modulate every block through adaptive LayerNorm (zero-initialised, so each block starts as the
identity). Noise follows diffusers' DDPMScheduler with epsilon prediction (the paper) or clean-sample
prediction, and clip_sample off (VAE latents are not confined to [-1, 1]).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from geomola.models.diffusion_common import make_scheduler, timestep_embedding
from geomola.models.pretrain_presets import DiffusionConfig


class AdaLNBlock(nn.Module):
    """Pre-norm self-attention + MLP block whose norms are shifted/scaled/gated by a condition."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, dropout: float = 0.0):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))
        self.mod = nn.Linear(dim, 6 * dim)
        nn.init.zeros_(self.mod.weight)
        nn.init.zeros_(self.mod.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, N, dim) under condition cond (B, dim)."""
        s1, c1, g1, s2, c2, g2 = self.mod(F.silu(cond))[:, None].chunk(6, dim=-1)
        b, n, d = x.shape
        h = self.norm1(x) * (1 + c1) + s1
        q, k, v = self.qkv(h).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        x = x + g1 * self.proj(a.transpose(1, 2).reshape(b, n, d))
        return x + g2 * self.mlp(self.norm2(x) * (1 + c2) + s2)


class LatentDenoiser(nn.Module):
    """eps_phi over latent windows (B, V, w, C, h, w') given the past window and the code vectors."""

    def __init__(
        self,
        cfg: DiffusionConfig,
        latent_channels: int,
        latent_size: tuple[int, int],
        window: int,
        n_views: int,
        code_dim: int,
        n_codes: int,
    ):
        super().__init__()
        p = cfg.latent_patch
        lh, lw = latent_size
        if lh % p or lw % p:
            raise ValueError(f"latent size {latent_size} is not a multiple of latent patch {p}")
        if cfg.hidden % cfg.heads:
            raise ValueError(f"diffusion hidden {cfg.hidden} is not divisible by heads {cfg.heads}")
        self.p, self.c, self.grid = p, latent_channels, (lh // p, lw // p)
        dim = cfg.hidden
        self.inp = nn.Linear(latent_channels * p * p, dim)
        self.pos = nn.Parameter(torch.randn(self.grid[0] * self.grid[1], dim) * 0.02)
        self.frame = nn.Parameter(torch.randn(2 * window, dim) * 0.02)  # past 0..w-1, future w..2w-1
        self.view = nn.Parameter(torch.zeros(n_views, dim))
        self.code_in = nn.Linear(code_dim, dim)
        self.code_pos = nn.Parameter(torch.randn(n_codes, dim) * 0.02)
        self.t_mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.blocks = nn.ModuleList(AdaLNBlock(dim, cfg.heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.depth))
        self.final_norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.final_mod = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, latent_channels * p * p)
        for lin in (self.final_mod, self.out):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def _tokens(self, lat: torch.Tensor, frame_offset: int) -> torch.Tensor:
        """(B, V, T, C, h, w') -> (B, V*T*n_tok, dim) patch tokens with their embeddings."""
        b, v, t, c, h, w = lat.shape
        p = self.p
        x = lat.reshape(b, v, t, c, h // p, p, w // p, p).permute(0, 1, 2, 4, 6, 3, 5, 7)
        x = self.inp(x.reshape(b, v, t, -1, c * p * p))  # (B, V, T, n_tok, dim)
        x = x + self.pos + self.frame[frame_offset : frame_offset + t, None] + self.view[:v, None, None]
        return x.flatten(1, 3)

    def _untokens(self, x: torch.Tensor, shape: torch.Size) -> torch.Tensor:
        """Inverse of the patching: (B, V*T*n_tok, C*p*p) -> (B, V, T, C, h, w')."""
        b, v, t, c, h, w = shape
        p = self.p
        x = x.reshape(b, v, t, h // p, w // p, c, p, p).permute(0, 1, 2, 5, 3, 6, 4, 7)
        return x.reshape(shape)

    def forward(self, noisy: torch.Tensor, k: torch.Tensor, past: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """Predicted noise (or clean sample, per cfg.prediction), shaped like noisy (B, V, w, C, h, w')."""
        w = past.shape[2]
        ctok = self.code_in(codes) + self.code_pos[: codes.shape[1]]
        cond = self.t_mlp(timestep_embedding(k, ctok.shape[-1])) + ctok.mean(1)
        x = torch.cat([ctok, self._tokens(past, 0), self._tokens(noisy, w)], dim=1)
        for blk in self.blocks:
            x = blk(x, cond)
        n_future = noisy.shape[1] * noisy.shape[2] * self.grid[0] * self.grid[1]
        shift, scale = self.final_mod(F.silu(cond))[:, None].chunk(2, dim=-1)
        y = self.out(self.final_norm(x[:, -n_future:]) * (1 + scale) + shift)
        return self._untokens(y, noisy.shape)


PREDICTIONS = ("epsilon", "sample")


def latent_scheduler(cfg: DiffusionConfig):
    """diffusers DDPMScheduler for VAE latents: the config's prediction type, no sample clipping."""
    if cfg.prediction not in PREDICTIONS:
        raise ValueError(f"diffusion prediction must be one of {PREDICTIONS}, got {cfg.prediction!r}")
    return make_scheduler(
        "ddpm",
        cfg.train_timesteps,
        cfg.beta_schedule,
        cfg.beta_start,
        cfg.beta_end,
        prediction_type=cfg.prediction,
        clip_sample=False,
    )


def make_sampler(cfg: DiffusionConfig, train_scheduler):
    """A fresh scheduler for sampling: ancestral DDPM, or deterministic DDIM (eta 0) on the same betas,
    its steps spread to end at 0 and start at the last training step."""
    from diffusers import DDIMScheduler, DDPMScheduler

    if cfg.sampler not in ("ddpm", "ddim"):
        raise ValueError(f"diffusion sampler must be 'ddpm' or 'ddim', got {cfg.sampler!r}")
    cls = DDIMScheduler if cfg.sampler == "ddim" else DDPMScheduler
    # "trailing" spacing starts sampling at the last training step (pure noise) for any step count;
    # diffusers' default "leading" starts below it and, with one step, at step 0
    return cls.from_config(train_scheduler.config, timestep_spacing="trailing")


class FutureBranch(nn.Module):
    """One modality's future predictor: the denoiser, its DDPM loss and ancestral sampling.

    The diffused target x0 is the future window itself (the paper), or with `cfg.residual` its
    change from the last past frame, scaled by 1/std measured on the first training batch (a
    buffer saved with the weights), so "nothing moves" is the zero prediction.
    """

    def __init__(
        self,
        cfg: DiffusionConfig,
        latent_channels: int,
        latent_size: tuple[int, int],
        window: int,
        n_views: int,
        code_dim: int,
        n_codes: int,
    ):
        super().__init__()
        if cfg.timestep_power <= 0:
            raise ValueError(f"diffusion timestep_power must be > 0, got {cfg.timestep_power}")
        if not 0.0 <= cfg.past_dropout <= 1.0:
            raise ValueError(f"diffusion past_dropout must be in [0, 1], got {cfg.past_dropout}")
        self.cfg = cfg
        self.denoiser = LatentDenoiser(cfg, latent_channels, latent_size, window, n_views, code_dim, n_codes)
        self.scheduler = latent_scheduler(cfg)
        self.register_buffer("target_scale", torch.tensor(0.0 if cfg.residual else 1.0))  # 0: not measured

    def to_target(self, past: torch.Tensor, future: torch.Tensor) -> torch.Tensor:
        """x0 of the diffusion for a future window (B, V, w, C, h, w') given its past."""
        if not self.cfg.residual:
            return future
        x0 = future - past[:, :, -1:]
        if float(self.target_scale) == 0.0 and self.training:
            with torch.no_grad():
                self.target_scale.fill_(1.0 / float(x0.std().clamp_min(1e-3)))
        return x0 * self.target_scale

    def from_target(self, past: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        """Inverse of `to_target`: the future window from a diffused x0."""
        if not self.cfg.residual:
            return x0
        scale = float(self.target_scale) or 1.0
        return x0 / scale + past[:, :, -1:]

    def seen_past(self, past: torch.Tensor) -> torch.Tensor:
        """The past window the denoiser gets: without its last frame (the current one, which the codes
        encode) with `hide_current`, always; in training also zeroed whole for a `past_dropout` share
        of the samples (their future must come from the codes)."""
        if self.cfg.hide_current:
            past = torch.cat([past[:, :, :-1], torch.zeros_like(past[:, :, -1:])], dim=2)
        p = self.cfg.past_dropout
        if not self.training or p <= 0.0:
            return past
        keep = torch.rand(past.shape[0], device=past.device) >= p
        return past * keep.to(past.dtype).view(-1, *([1] * (past.dim() - 1)))

    def draw_timesteps(self, n: int, device: torch.device) -> torch.Tensor:
        """n training noise levels in [0, T): uniform, or leaning to T with timestep_power > 1."""
        T, power = self.cfg.train_timesteps, self.cfg.timestep_power
        if power == 1.0:
            return torch.randint(0, T, (n,), device=device)
        u = torch.rand(n, device=device) ** (1.0 / power)
        return (u * T).long().clamp_max(T - 1)

    def loss(
        self, past: torch.Tensor, future: torch.Tensor, codes: torch.Tensor, frame_weight: torch.Tensor | None = None
    ) -> torch.Tensor:
        """E_{k, eps} ||eps - eps_phi(h_k, k, past, codes)||^2, one random k per sample (with
        prediction "sample": ||x0 - x0_phi(...)||^2).

        frame_weight (B, w) (e.g. 0 for padded frames past an episode end) weights future frames.
        """
        x0 = self.to_target(past, future)
        b = x0.shape[0]
        k = self.draw_timesteps(b, x0.device)
        eps = torch.randn_like(x0)
        noisy = self.scheduler.add_noise(x0, eps, k)
        goal = x0 if self.cfg.prediction == "sample" else eps
        err = (self.denoiser(noisy, k, self.seen_past(past), codes) - goal) ** 2
        if frame_weight is None:
            return err.mean()
        per_frame = err.flatten(3).mean(-1).mean(1)  # (B, w), averaged over views
        wgt = frame_weight.to(per_frame)
        return (per_frame * wgt).sum() / wgt.sum().clamp_min(1.0)

    @torch.no_grad()
    def sample(
        self,
        past: torch.Tensor,
        codes: torch.Tensor,
        steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Future latents (B, V, w, C, h, w') by DDPM sampling in `steps` steps (default: config)."""
        from diffusers.utils.torch_utils import randn_tensor

        sched = make_sampler(self.cfg, self.scheduler)
        sched.set_timesteps(steps or self.cfg.inference_steps, device=past.device)
        seen = self.seen_past(past)
        x = randn_tensor(past.shape, generator=generator, device=past.device, dtype=past.dtype)
        for t in sched.timesteps:
            k = torch.full((past.shape[0],), int(t), device=past.device, dtype=torch.long)
            out = self.denoiser(x, k, seen, codes)
            x = sched.step(out, t, x, generator=generator).prev_sample
        return self.from_target(past, x)
