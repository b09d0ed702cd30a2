"""Random augmentation of the VAEs' training frames, so a VAE fitted on few episodes does not memorise them.

An autoencoder's input is its own target, so any plausible-looking frame is a valid training example:
each frame gets a random zoom, shift and horizontal flip (one affine resampling, nearest-neighbour for
pointmaps so no point is blended across a depth edge, the new border marked invalid), and pointmaps
also a random similarity transform of their values (scale, rotation about the vertical axis, shift)
in the normalised box, so the VAE learns to encode geometry it has not seen at those coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class AugmentRanges:
    """How far each random change goes (zoom as a factor, shift as a share of the image or box)."""

    zoom: tuple[float, float] = (0.8, 1.25)
    shift: float = 0.15
    flip: float = 0.5
    value_scale: tuple[float, float] = (0.8, 1.2)
    value_yaw_deg: float = 30.0
    value_shift: float = 0.2
    # one shift for all three channels (a range input repeats one distance on them: the scene moved along
    # the rays) instead of one per axis
    shared_shift: bool = False


def _uniform(n: int, lo: float, hi: float, gen: torch.Generator | None, device: torch.device) -> torch.Tensor:
    """n draws from U(lo, hi)."""
    return lo + (hi - lo) * torch.rand(n, generator=gen, device=device)


def _image_affines(n: int, ranges: AugmentRanges, gen: torch.Generator | None, device: torch.device) -> torch.Tensor:
    """(n, 2, 3) affine_grid matrices: output pixel -> input pixel, in [-1, 1] image coordinates."""
    inv_zoom = 1.0 / _uniform(n, *ranges.zoom, gen, device)
    flip = torch.where(torch.rand(n, generator=gen, device=device) < ranges.flip, -1.0, 1.0)
    theta = torch.zeros(n, 2, 3, device=device)
    theta[:, 0, 0] = inv_zoom * flip
    theta[:, 1, 1] = inv_zoom
    theta[:, :, 2] = _uniform(2 * n, -2 * ranges.shift, 2 * ranges.shift, gen, device).view(n, 2)
    return theta


def _value_similarity(x: torch.Tensor, ranges: AugmentRanges, gen: torch.Generator | None) -> torch.Tensor:
    """Per-frame scale * yaw-rotation + shift of (N, 3, H, W) normalised xyz (z is the vertical axis)."""
    n, dev = x.shape[0], x.device
    scale = _uniform(n, *ranges.value_scale, gen, dev)
    yaw = _uniform(n, -ranges.value_yaw_deg, ranges.value_yaw_deg, gen, dev) * (math.pi / 180.0)
    c, s = torch.cos(yaw), torch.sin(yaw)
    rot = torch.zeros(n, 3, 3, device=dev)
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -s, s, c, 1.0
    draws = 1 if ranges.shared_shift else 3
    shift = _uniform(draws * n, -ranges.value_shift, ranges.value_shift, gen, dev).view(n, draws, 1, 1)
    return torch.einsum("nij,njhw->nihw", rot * scale.view(n, 1, 1), x) + shift


def augment_frames(
    x: torch.Tensor,
    valid: torch.Tensor | None,
    ranges: AugmentRanges = AugmentRanges(),
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Randomly zoomed/shifted/flipped (N, 3, H, W) frames; with `valid` (N, 1, H, W) they are pointmaps.

    RGB is resampled bilinearly with the border filled by edge pixels; pointmaps by nearest neighbour,
    their values moved by a random similarity, invalid pixels kept at 0 and the new border invalid.
    """
    theta = _image_affines(x.shape[0], ranges, generator, x.device)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    if valid is None:
        return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False), None
    moved = _value_similarity(x, ranges, generator)
    both = torch.cat([moved, valid.to(x.dtype)], dim=1)
    out = F.grid_sample(both, grid, mode="nearest", padding_mode="zeros", align_corners=False)
    new_valid = out[:, 3:] > 0.5
    return torch.where(new_valid, out[:, :3], torch.zeros_like(out[:, :3])), new_valid
