"""Pointmap and RGB KL autoencoders (diffusers AutoencoderKL), their losses and image metrics.

Both VAEs see 3-channel images in [-1, 1], channels first: RGB from uint8, pointmaps from
world-frame metres mapped by a box (`PointmapNormalizer`). Invalid pointmap pixels (NaN) are
filled with 0 before encoding and masked out of the loss, so their stored values never matter.
Latents are standardised as (mode - shift) * scale, with shift/scale measured on the data
(`calibrate_latent_stats`) and kept as buffers so they travel with the weights. A pointmap VAE may
also carry its input's low-pass grid as extra latent channels and code only the rest
(`geomola.models.lowpass`, `LatentModelConfig.pointmap_lowpass`).
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn

from geomola.errors import InputError
from geomola.models.lowpass import lowpass_grid, upsample_grid
from geomola.models.pretrain_presets import VAEConfig

LATENT_STATS_FILE = "geomola_latent_stats.json"


# ----------------------------------------------------------------------------- normalisation
@dataclass
class PointmapNormalizer:
    """Maps world-frame metres to [-1, 1] per axis by the box [lo, hi] (the dataset's scene bounds).

    Same arithmetic as geomola.data.windows.normalize_points (span floored at 1e-6 m), without its
    clipping, so decoded predictions map back to metres exactly.
    """

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def _box(self, ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Box corner lo and span on ref's device."""
        lo = torch.as_tensor(self.lo, dtype=torch.float32, device=ref.device)
        hi = torch.as_tensor(self.hi, dtype=torch.float32, device=ref.device)
        return lo, (hi - lo).clamp_min(1e-6)

    def normalize(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., 3) metres with NaN invalid -> ((..., 3) in [-1, 1] with 0 at invalid, valid (...))."""
        points = points.float()
        valid = torch.isfinite(points).all(dim=-1)
        lo, span = self._box(points)
        x = 2.0 * (points - lo) / span - 1.0
        return torch.where(valid[..., None], x, torch.zeros_like(x)), valid

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Inverse of `normalize`: (..., 3) normalised -> metres."""
        lo, span = self._box(x)
        return (x.float() + 1.0) * 0.5 * span + lo


def rgb_to_input(rgb: torch.Tensor) -> torch.Tensor:
    """uint8 (..., H, W, 3) or float [0, 1] -> float (..., 3, H, W) in [-1, 1]."""
    x = rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()
    return (x * 2.0 - 1.0).movedim(-1, -3)


def input_to_rgb(x: torch.Tensor) -> torch.Tensor:
    """float (..., 3, H, W) in [-1, 1] -> float (..., H, W, 3) in [0, 1] (clamped)."""
    return ((x.float() + 1.0) * 0.5).clamp(0.0, 1.0).movedim(-3, -1)


def pointmap_to_input(points: torch.Tensor, norm: PointmapNormalizer) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., H, W, 3) metres -> ((..., 3, H, W) normalised, (..., 1, H, W) bool valid mask)."""
    x, valid = norm.normalize(points)
    return x.movedim(-1, -3), valid.unsqueeze(-3)


def input_to_pointmap(x: torch.Tensor, norm: PointmapNormalizer) -> torch.Tensor:
    """(..., 3, H, W) normalised (a VAE decode) -> (..., H, W, 3) metres."""
    return norm.denormalize(x.float().movedim(-3, -1))


# ----------------------------------------------------------------------------- the VAE wrapper
def _has_temporal_decoder(vae: nn.Module) -> bool:
    """Whether `vae` is SVD's AutoencoderKLTemporalDecoder (its decode needs num_frames)."""
    return type(vae).__name__ == "AutoencoderKLTemporalDecoder"


class KLAutoencoder(nn.Module):
    """A diffusers KL autoencoder with standardised latents and a masked reconstruction loss.

    With `lowpass_channels` c > 0 the latent ends with c more channels: the input's low-pass grid (the
    mean of each latent cell's valid pixels, standardised by its own shift/scale), and the diffusers
    VAE codes the input minus that grid's bilinear upsampling; decoding adds the upsampling back.
    """

    def __init__(self, vae: nn.Module, loss: str = "l1", kl_weight: float = 1e-4, lowpass_channels: int = 0):
        super().__init__()
        if loss not in ("l1", "mse"):
            raise ValueError(f"VAE loss must be 'l1' or 'mse', got {loss!r}")
        if lowpass_channels not in (0, 1, 3):
            raise ValueError(f"lowpass_channels must be 0, 1 or 3, got {lowpass_channels}")
        self.vae = vae
        self.loss_kind = loss
        self.kl_weight = float(kl_weight)
        self.lowpass_channels = int(lowpass_channels)
        self.register_buffer("latent_shift", torch.zeros(()))
        self.register_buffer("latent_scale", torch.ones(()))
        if self.lowpass_channels:  # only then, so the weights of VAEs without it keep their keys
            self.register_buffer("lowpass_shift", torch.zeros(()))
            self.register_buffer("lowpass_scale", torch.ones(()))

    @property
    def latent_channels(self) -> int:
        """Channels of the latent (the VAE's own, then the low-pass grid's)."""
        return int(self.vae.config.latent_channels) + self.lowpass_channels

    @property
    def downsample(self) -> int:
        """Spatial factor from image to latent."""
        return 2 ** (len(self.vae.config.block_out_channels) - 1)

    def split(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """What the diffusers VAE codes of x (B, 3, H, W) (invalid pixels 0), and the raw low-pass grid
        (B, c, h, w) (None without one): with a grid, x minus its upsampling."""
        v = None if valid is None else valid.to(x.dtype)
        if v is not None:
            x = x * v
        if not self.lowpass_channels:
            return x, None
        grid = lowpass_grid(x, valid, self.downsample, self.lowpass_channels)
        rest = x - upsample_grid(grid, self.downsample, x.shape[1])
        return (rest if v is None else rest * v), grid

    def posterior(self, x: torch.Tensor, valid: torch.Tensor | None = None):
        """The diagonal-Gaussian posterior of x (B, 3, H, W) (of its residual with a low-pass grid)."""
        return self.vae.encode(self.split(x, valid)[0]).latent_dist

    def encode(
        self,
        x: torch.Tensor,
        valid: torch.Tensor | None = None,
        sample: bool = False,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Standardised latents (B, C, h, w): posterior mode (or a sample), shifted and scaled, then the
        standardised low-pass grid where there is one."""
        rest, grid = self.split(x, valid)
        post = self.vae.encode(rest).latent_dist
        z = post.sample(generator) if sample else post.mode()
        z = (z - self.latent_shift) * self.latent_scale
        if grid is None:
            return z
        return torch.cat([z, (grid - self.lowpass_shift) * self.lowpass_scale], dim=1)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Images (B, 3, H, W) in the normalised space from standardised latents (B, C, h, w)."""
        if not self.lowpass_channels:
            return self._decode_raw(z / self.latent_scale + self.latent_shift)
        c = self.lowpass_channels
        rest = self._decode_raw(z[:, :-c] / self.latent_scale + self.latent_shift)
        grid = z[:, -c:] / self.lowpass_scale + self.lowpass_shift
        return rest + upsample_grid(grid, self.downsample, rest.shape[1])

    def _decode_raw(self, raw: torch.Tensor) -> torch.Tensor:
        """Decode unstandardised latents, each frame on its own."""
        if _has_temporal_decoder(self.vae):
            return self.vae.decode(raw, num_frames=1).sample
        return self.vae.decode(raw).sample

    def encode_frames(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Encode any leading shape (..., 3, H, W) -> (..., C, h, w) with the posterior mode."""
        lead = x.shape[:-3]
        flat = x.reshape(-1, *x.shape[-3:])
        fv = None if valid is None else valid.reshape(-1, *valid.shape[-3:])
        z = self.encode(flat, fv)
        return z.reshape(*lead, *z.shape[-3:])

    def decode_frames(self, z: torch.Tensor) -> torch.Tensor:
        """Decode any leading shape (..., C, h, w) -> (..., 3, H, W)."""
        lead = z.shape[:-3]
        x = self.decode(z.reshape(-1, *z.shape[-3:]))
        return x.reshape(*lead, *x.shape[-3:])

    def reconstruction_loss(
        self, x: torch.Tensor, valid: torch.Tensor | None = None, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, dict]:
        """Masked L1/MSE over valid pixels + kl_weight * KL per latent element; (loss, metrics). With a
        low-pass grid the target is the residual (its upsampling is added back exactly on decode)."""
        target = self.split(x, valid)[0]
        post = self.vae.encode(target).latent_dist
        recon = self._decode_raw(post.sample(generator))
        rec = masked_mean(_pixel_error(recon, target, self.loss_kind), valid)
        kl = post.kl().mean() / post.mean[0].numel()
        loss = rec + self.kl_weight * kl
        return loss, {"rec": float(rec.detach()), "kl": float(kl.detach()), "loss": float(loss.detach())}

    @torch.no_grad()
    def reconstruct(self, x: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Deterministic decode(encode(x)) through the standardised latent."""
        return self.decode(self.encode(x, valid))


def _pixel_error(pred: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    """Per-pixel error (B, 1, H, W), averaged over channels."""
    err = (pred - target).abs() if kind == "l1" else (pred - target) ** 2
    return err.mean(dim=1, keepdim=True)


def masked_mean(err: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """Mean of err (B, 1, H, W) over valid pixels (all pixels when valid is None); 0 if none."""
    if valid is None:
        return err.mean()
    m = valid.to(err.dtype)
    return (err * m).sum() / m.sum().clamp_min(1.0)


def build_vae(cfg: VAEConfig, sample_size: int = 64, lowpass_channels: int = 0) -> KLAutoencoder:
    """A randomly initialised KL autoencoder of the configured shape (with a low-pass grid of
    `lowpass_channels` channels; 0: none)."""
    from diffusers import AutoencoderKL

    n = len(cfg.block_out_channels)
    vae = AutoencoderKL(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * n,
        up_block_types=("UpDecoderBlock2D",) * n,
        block_out_channels=tuple(cfg.block_out_channels),
        layers_per_block=cfg.layers_per_block,
        latent_channels=cfg.latent_channels,
        norm_num_groups=cfg.norm_num_groups,
        sample_size=sample_size,
        mid_block_add_attention=cfg.mid_block_attention,
    )
    return KLAutoencoder(vae, loss=cfg.loss, kl_weight=cfg.kl_weight, lowpass_channels=lowpass_channels)


def _diffusers_folder(path: Path) -> Path:
    """The folder holding a diffusers VAE config: `path` itself or its `vae/` subfolder."""
    for cand in (path, path / "vae"):
        if (cand / "config.json").is_file():
            return cand
    raise InputError(path, "no config.json here or in vae/: not a diffusers VAE folder")


def load_diffusers_vae(path: str | Path, cfg: VAEConfig | None = None) -> KLAutoencoder:
    """Pretrained AutoencoderKL (or SVD's AutoencoderKLTemporalDecoder) from a local folder."""
    import diffusers

    folder = _diffusers_folder(Path(path))
    try:
        meta = json.loads((folder / "config.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(folder / "config.json", f"unreadable VAE config: {exc}") from exc
    name = meta.get("_class_name", "AutoencoderKL")
    if name not in ("AutoencoderKL", "AutoencoderKLTemporalDecoder"):
        raise InputError(
            folder / "config.json",
            f"unsupported VAE class {name!r} (expected AutoencoderKL or AutoencoderKLTemporalDecoder)",
        )
    try:
        vae = getattr(diffusers, name).from_pretrained(folder, local_files_only=True, low_cpu_mem_usage=False)
    except (OSError, ValueError, RuntimeError) as exc:
        raise InputError(folder, f"cannot load VAE weights: {exc}") from exc
    cfg = cfg or VAEConfig()
    s = read_latent_stats(folder / LATENT_STATS_FILE)
    model = KLAutoencoder(vae, loss=cfg.loss, kl_weight=cfg.kl_weight, lowpass_channels=s.get("lowpass_channels", 0))
    if s:
        model.latent_shift.fill_(s["shift"])
        model.latent_scale.fill_(s["scale"])
    if model.lowpass_channels:
        model.lowpass_shift.fill_(s["lowpass_shift"])
        model.lowpass_scale.fill_(s["lowpass_scale"])
    return model


def read_latent_stats(path: Path) -> dict[str, float]:
    """The latent shift/scale (and low-pass grid) that `save_vae` wrote, checked; {} when the file is absent
    (a VAE from elsewhere, not yet calibrated). InputError naming the file for anything malformed."""
    if not path.is_file():
        return {}
    try:
        s = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(path, f"unreadable latent statistics: {exc}") from exc
    if not isinstance(s, dict):
        raise InputError(path, f"expected a JSON object of latent statistics, got {type(s).__name__}")
    channels = s.get("lowpass_channels", 0)
    if channels not in (0, 1, 3) or isinstance(channels, bool):
        raise InputError(path, f"lowpass_channels is {channels!r}; expected 0, 1 or 3")
    keys = ("shift", "scale") + (("lowpass_shift", "lowpass_scale") if channels else ())
    out: dict[str, float] = {"lowpass_channels": int(channels)}
    for key in keys:
        value = s.get(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(path, f"{key} is {value!r}; expected a finite number")
        if key.endswith("scale") and value <= 0:
            raise InputError(path, f"{key} is {value!r}; a scale must be positive")
        out[key] = float(value)
    return out


def check_lowpass(model: KLAutoencoder, expected: int, folder: str | Path) -> KLAutoencoder:
    """The loaded VAE if its low-pass grid has the channels the config expects; InputError naming the
    folder otherwise (e.g. a VAE trained before `model.pointmap_lowpass` was switched on)."""
    if model.lowpass_channels != expected:
        raise InputError(
            folder,
            f"this VAE carries a low-pass grid of {model.lowpass_channels} channel(s), the config expects "
            f"{expected} (model.pointmap_lowpass): train the VAEs again for this config",
        )
    return model


def save_vae(model: KLAutoencoder, folder: str | Path) -> Path:
    """Write the VAE in diffusers format (safetensors) plus its latent shift/scale."""
    folder = Path(folder)
    model.vae.save_pretrained(folder, safe_serialization=True)
    stats = {"shift": float(model.latent_shift), "scale": float(model.latent_scale)}
    if model.lowpass_channels:
        stats.update(
            lowpass_channels=model.lowpass_channels,
            lowpass_shift=float(model.lowpass_shift),
            lowpass_scale=float(model.lowpass_scale),
        )
    (folder / LATENT_STATS_FILE).write_text(json.dumps(stats))
    return folder


def init_pointmap_vae_from_rgb(rgb_vae: KLAutoencoder, lowpass_channels: int = 0) -> KLAutoencoder:
    """A pointmap VAE starting from the RGB VAE's weights (the paper's initialisation), with a low-pass
    grid of `lowpass_channels` channels (0: none)."""
    pm = KLAutoencoder(
        copy.deepcopy(rgb_vae.vae), rgb_vae.loss_kind, rgb_vae.kl_weight, lowpass_channels=lowpass_channels
    )
    pm.requires_grad_(True)
    return pm


@torch.no_grad()
def calibrate_latent_stats(
    model: KLAutoencoder, batches: Iterable[tuple[torch.Tensor, torch.Tensor | None]]
) -> tuple[float, float]:
    """Set shift = mean and scale = 1/std of the raw latents (posterior mode) over `batches`, and the
    same of the low-pass grid where the model has one; returns the latents' (shift, scale)."""
    latents, grids = _Moments(), _Moments()
    for x, valid in batches:
        rest, grid = model.split(x, valid)
        latents.add(model.vae.encode(rest).latent_dist.mode())
        if grid is not None:
            grids.add(grid)
    if latents.count == 0:
        raise ValueError("calibrate_latent_stats needs at least one batch")
    mean, std = latents.mean_std()
    model.latent_shift.fill_(mean)
    model.latent_scale.fill_(1.0 / std)
    if model.lowpass_channels:
        grid_mean, grid_std = grids.mean_std()
        model.lowpass_shift.fill_(grid_mean)
        model.lowpass_scale.fill_(1.0 / grid_std)
    return mean, 1.0 / std


class _Moments:
    """Running count, sum and sum of squares of tensors' elements (float64)."""

    def __init__(self) -> None:
        self.count, self.s1, self.s2 = 0, 0.0, 0.0

    def add(self, t: torch.Tensor) -> None:
        t = t.double()
        self.count += t.numel()
        self.s1 += float(t.sum())
        self.s2 += float((t * t).sum())

    def mean_std(self) -> tuple[float, float]:
        """Mean and standard deviation (at least 1e-6) of everything added."""
        mean = self.s1 / self.count
        return mean, max(self.s2 / self.count - mean * mean, 1e-12) ** 0.5


# ----------------------------------------------------------------------------- metrics
def pointmap_error_mm(pred_m: torch.Tensor, target_m: torch.Tensor, valid: torch.Tensor) -> dict:
    """Euclidean error in mm over valid pixels: median, p90, mean, and per-pixel L1 (mean |d|)."""
    valid = valid.reshape(pred_m.shape[:-1]).bool() & torch.isfinite(target_m).all(-1)
    if not bool(valid.any()):
        return {"median_mm": float("nan"), "p90_mm": float("nan"), "mean_mm": float("nan"), "l1_mm": float("nan")}
    d = (pred_m.float() - target_m.float())[valid] * 1000.0
    e = d.norm(dim=-1)
    return {
        "median_mm": float(e.median()),
        "p90_mm": float(torch.quantile(e, 0.9)),
        "mean_mm": float(e.mean()),
        "l1_mm": float(d.abs().mean()),
    }


def chamfer_mm(
    pred_m: torch.Tensor,
    pred_valid: torch.Tensor,
    target_m: torch.Tensor,
    target_valid: torch.Tensor,
    max_points: int = 4096,
    seed: int = 0,
) -> float:
    """Symmetric Chamfer distance in mm ((mean nn-dist a->b + b->a) / 2) of two (H, W, 3) pointmaps.

    Above max_points pixels, one random pixel subset is drawn for both maps, so two equal maps
    still score exactly 0.
    """
    a_all, b_all = pred_m.reshape(-1, 3).float(), target_m.reshape(-1, 3).float()
    av, bv = pred_valid.reshape(-1).bool(), target_valid.reshape(-1).bool()
    if a_all.shape[0] > max_points:
        keep = torch.randperm(a_all.shape[0], generator=torch.Generator().manual_seed(seed))[:max_points]
        keep = keep.to(a_all.device)
        a_all, b_all, av, bv = a_all[keep], b_all[keep], av[keep], bv[keep]
    a, b = a_all[av], b_all[bv]
    if a.shape[0] == 0 or b.shape[0] == 0:
        return float("nan")
    d = torch.cdist(a, b)
    return float((d.min(1).values.mean() + d.min(0).values.mean()) * 0.5 * 1000.0)


def psnr(pred01: torch.Tensor, target01: torch.Tensor) -> float:
    """Mean per-image PSNR in dB of (..., H, W, 3) images in [0, 1]."""
    p = pred01.float().reshape(-1, *pred01.shape[-3:])
    t = target01.float().reshape(-1, *target01.shape[-3:])
    mse = ((p - t) ** 2).flatten(1).mean(1).clamp_min(1e-10)
    return float((10.0 * torch.log10(1.0 / mse)).mean())


__all__ = [
    "PointmapNormalizer",
    "KLAutoencoder",
    "build_vae",
    "load_diffusers_vae",
    "save_vae",
    "init_pointmap_vae_from_rgb",
    "calibrate_latent_stats",
    "rgb_to_input",
    "input_to_rgb",
    "pointmap_to_input",
    "input_to_pointmap",
    "masked_mean",
    "pointmap_error_mm",
    "chamfer_mm",
    "psnr",
]
