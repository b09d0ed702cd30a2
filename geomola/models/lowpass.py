"""The low-pass part of a pointmap VAE's latent: each latent cell's mean value, upsampled back bilinearly.

A VAE fitted on few episodes decodes frames of an unseen scene at the distances it was trained on (on
the RLBench sample most of its held-out error was a shift of the whole frame). Carrying each f x f
cell's mean input (f = the VAE's downsampling, so the grid is the latent grid) as extra latent
channels, and training the VAE on what the bilinear upsampling of that grid misses, passes the level
of every region through unlearned: the VAE only codes the residual detail (edges, small shapes).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def lowpass_grid(x: torch.Tensor, valid: torch.Tensor | None, factor: int, channels: int) -> torch.Tensor:
    """(B, channels, H/f, W/f) mean over the valid pixels of each f x f cell of x's first `channels`
    channels (B, C, H, W); a cell with none takes its frame's valid mean (0 for a frame with none)."""
    x = x[:, :channels]
    v = torch.ones_like(x[:, :1]) if valid is None else valid.to(x.dtype)
    num, den = F.avg_pool2d(x * v, factor), F.avg_pool2d(v, factor)
    frame = (x * v).sum(dim=(2, 3), keepdim=True) / v.sum(dim=(2, 3), keepdim=True).clamp_min(1.0)
    return torch.where(den > 0, num / den.clamp_min(1e-12), frame.expand_as(num))


def upsample_grid(grid: torch.Tensor, factor: int, out_channels: int) -> torch.Tensor:
    """The grid (B, c, h, w) bilinearly upsampled f times to (B, out_channels, f*h, f*w); one grid
    channel fills every output channel (a range input repeats its one value on three)."""
    up = F.interpolate(grid, scale_factor=factor, mode="bilinear", align_corners=False)
    return up.expand(-1, out_channels, -1, -1) if up.shape[1] == 1 else up
