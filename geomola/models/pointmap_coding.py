"""What the pointmap VAE sees: world points in metres <-> its 3-channel input in [-1, 1].

Two codings (`LatentModelConfig.pointmap_input`):
  "xyz"    world XYZ mapped per axis by the scene box (`PointmapNormalizer`), as the paper does;
  "range"  each pixel's distance from its camera centre, mapped by the run's range box and repeated
           on the 3 channels; points come back as centre + range * unit ray. A conv VAE then fits
           the same function (a distance) at every pixel, instead of learning where each pixel's
           ray points: on the RLBench sample and on ALOHA it reconstructs held-out frames with a
           fraction of the world-XYZ error (benchmarks/RESULTS.md). It needs each pixel's ray and
           camera centre (`FrameWindowDataset(rays=True)`).
Both take and give metres as (..., H, W, 3) with NaN invalid, and VAE inputs as (..., 3, H, W).
`encode(geometry)` and `decode(x, geometry)` are the one interface both share: a `FrameGeometry`
holds whatever a coding may need of the frames (their points, and their rays where they were read).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from geomola.errors import InputError
from geomola.models.pretrain_presets import LatentModelConfig
from geomola.models.vae import PointmapNormalizer


@dataclass(frozen=True)
class FrameGeometry:
    """Frames' points in metres (..., H, W, 3), NaN invalid, and where the frames were read with rays,
    each pixel's unit world ray (..., H, W, 3), its camera centre (..., 3) and its point's distance from
    that centre (..., H, W; unclipped)."""

    metres: torch.Tensor
    rays: torch.Tensor | None = None
    origin: torch.Tensor | None = None
    ranges: torch.Tensor | None = None

    def flatten(self, start: int, end: int) -> FrameGeometry:
        """The same frames with leading axes start..end merged (as `torch.flatten`)."""
        return FrameGeometry(*(None if t is None else t.flatten(start, end) for t in self._tensors()))

    def to(self, device: torch.device) -> FrameGeometry:
        """The same frames on `device`."""
        return FrameGeometry(*(None if t is None else t.to(device) for t in self._tensors()))

    def _tensors(self) -> tuple[torch.Tensor | None, ...]:
        return self.metres, self.rays, self.origin, self.ranges


class XYZCoding:
    """World XYZ by the scene box (the paper's pointmap input); needs no rays."""

    def __init__(self, lo: tuple[float, ...], hi: tuple[float, ...]):
        self.normalizer = PointmapNormalizer(tuple(lo), tuple(hi))

    def to_input(self, metres: torch.Tensor) -> torch.Tensor:
        """(..., H, W, 3) metres, NaN invalid -> (..., 3, H, W) VAE input, clipped to the box, 0 invalid."""
        x, _ = self.normalizer.normalize(metres)
        return x.clamp(-1.0, 1.0).movedim(-1, -3)

    def to_metres(self, x: torch.Tensor) -> torch.Tensor:
        """(..., 3, H, W) VAE output -> (..., H, W, 3) metres."""
        return self.normalizer.denormalize(x.float().movedim(-3, -1))

    def encode(self, frames: FrameGeometry) -> torch.Tensor:
        """The VAE input of `frames`: their points by the scene box."""
        return self.to_input(frames.metres)

    def decode(self, x: torch.Tensor, frames: FrameGeometry) -> torch.Tensor:
        """Metres of VAE outputs x (the frames' cameras play no part in world xyz)."""
        return self.to_metres(x)


class RangeCoding:
    """Distance from the camera centre along each pixel's ray, by the range box [lo, hi] metres; the
    points rebuilt are clipped to the scene box [box_lo, box_hi], as the windows' points are."""

    def __init__(self, lo: float, hi: float, box_lo: tuple[float, ...], box_hi: tuple[float, ...]):
        if not hi > lo >= 0.0:
            raise ValueError(f"range box must have 0 <= lo < hi, got [{lo}, {hi}]")
        self.lo, self.hi = float(lo), float(hi)
        self.box_lo, self.box_hi = tuple(box_lo), tuple(box_hi)

    def to_input(self, metres: torch.Tensor, ranges: torch.Tensor) -> torch.Tensor:
        """Ranges (..., H, W) in metres of the points (..., H, W, 3) (NaN invalid) -> (..., 3, H, W)
        VAE input, the range box mapped to [-1, 1] on every channel, 0 invalid."""
        valid = torch.isfinite(metres).all(dim=-1)
        x = (2.0 * (ranges.float() - self.lo) / (self.hi - self.lo) - 1.0).clamp(-1.0, 1.0)
        x = torch.where(valid, x, torch.zeros_like(x))
        return x.unsqueeze(-3).expand(*x.shape[:-2], 3, *x.shape[-2:])

    def to_metres(self, x: torch.Tensor, rays: torch.Tensor, origin: torch.Tensor) -> torch.Tensor:
        """(..., 3, H, W) VAE output (the channels' mean is the range) -> (..., H, W, 3) metres along
        the unit rays (..., H, W, 3) from origin (..., 3), clipped to the scene box."""
        r = (x.float().mean(dim=-3) + 1.0) * 0.5 * (self.hi - self.lo) + self.lo
        points = origin[..., None, None, :] + r[..., None] * rays
        lo = torch.as_tensor(self.box_lo, dtype=points.dtype, device=points.device)
        hi = torch.as_tensor(self.box_hi, dtype=points.dtype, device=points.device)
        return torch.minimum(torch.maximum(points, lo), hi)

    def encode(self, frames: FrameGeometry) -> torch.Tensor:
        """The VAE input of `frames`: their points' ranges; InputError if they were read without rays."""
        _check_rays(frames)
        return self.to_input(frames.metres, frames.ranges)

    def decode(self, x: torch.Tensor, frames: FrameGeometry) -> torch.Tensor:
        """Metres of VAE outputs x along the rays of `frames`' pixels; InputError without rays."""
        _check_rays(frames)
        return self.to_metres(x, frames.rays, frames.origin)


def _check_rays(frames: FrameGeometry) -> None:
    """InputError naming the fix when frames for the range coding were read without their rays."""
    if frames.rays is None or frames.origin is None or frames.ranges is None:
        raise InputError(
            None,
            "model.pointmap_input 'range' needs each pixel's ray: these frame windows have none (build them "
            "with geomola.runs.samples.frame_windows, FrameWindowDataset(rays=True), or re-export for this config)",
        )


def lowpass_channels(cfg: LatentModelConfig, branch: str = "pointmap") -> int:
    """Channels of a branch's VAE low-pass grid (`pointmap_lowpass`): for the pointmap VAE one range, or
    x, y and z; 0 when off and for the RGB VAE."""
    if branch != "pointmap" or not cfg.pointmap_lowpass:
        return 0
    return 1 if cfg.pointmap_input == "range" else 3


def pointmap_coding(cfg: LatentModelConfig) -> XYZCoding | RangeCoding:
    """The coding a latent model config names (`pointmap_input`), with its boxes."""
    if cfg.pointmap_input == "range":
        return RangeCoding(cfg.range_lo, cfg.range_hi, cfg.bounds_lo, cfg.bounds_hi)
    return XYZCoding(cfg.bounds_lo, cfg.bounds_hi)


def range_box(
    centres: torch.Tensor, lo: tuple[float, ...], hi: tuple[float, ...], margin: float = 0.05
) -> tuple[float, float]:
    """[near, far] metres: the nearest and farthest distances from any camera centre (N, 3) to the
    scene box [lo, hi], widened by `margin` of the span (near not below 0). Every point of the box
    lies inside it from every one of these centres."""
    c = torch.as_tensor(centres, dtype=torch.float64).reshape(-1, 3)
    lo_t, hi_t = torch.as_tensor(lo, dtype=torch.float64), torch.as_tensor(hi, dtype=torch.float64)
    near = (c - c.clamp(lo_t, hi_t)).norm(dim=-1).min()
    far = torch.maximum((c - lo_t).abs(), (c - hi_t).abs()).norm(dim=-1).max()
    pad = margin * float(far - near)
    return max(0.0, float(near) - pad), float(far) + pad
