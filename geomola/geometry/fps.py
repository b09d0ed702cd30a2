"""Farthest point sampling on 3D positions, batched in torch (the policy's scene-token subsampling)."""

from __future__ import annotations

import torch


def _first_indices(valid: torch.Tensor, seed: int | None, generator: torch.Generator | None) -> torch.Tensor:
    """One uniformly random valid index per batch item, reproducible from seed or generator."""
    B, N = valid.shape
    if generator is None and seed is not None:
        generator = torch.Generator().manual_seed(int(seed))
    gen_device = generator.device if generator is not None else valid.device
    scores = torch.rand(B, N, generator=generator, device=gen_device).to(valid.device)
    scores = torch.where(valid, scores, torch.full_like(scores, -1.0))
    return scores.argmax(dim=1)


def farthest_point_sampling(
    points: torch.Tensor,
    k: int,
    valid: torch.Tensor | None = None,
    seed: int | None = 0,
    generator: torch.Generator | None = None,
    start: torch.Tensor | None = None,
) -> torch.Tensor:
    """Indices (B, k) of k points per item chosen greedily, each farthest from those chosen so far.

    The first index is a random valid point (from seed, or generator when given; seed=None and
    no generator uses torch's global RNG), or start (B,) when given. Invalid points are never
    chosen; an item with fewer than k valid points repeats valid ones. Ties go to the lowest
    index, so results are deterministic. Vectorised over the batch, one step per pick.
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"farthest_point_sampling: points must be (B, N, 3), got {tuple(points.shape)}")
    B, N, _ = points.shape
    if k < 1:
        raise ValueError(f"farthest_point_sampling: k must be >= 1, got {k}")
    if valid is None:
        valid = torch.ones(B, N, dtype=torch.bool, device=points.device)
    else:
        valid = valid.to(device=points.device, dtype=torch.bool)
        if valid.shape != (B, N):
            raise ValueError(f"farthest_point_sampling: valid must be {(B, N)}, got {tuple(valid.shape)}")
        empty = ~valid.any(dim=1)
        if bool(empty.any()):
            items = empty.nonzero().flatten().tolist()
            raise ValueError(f"farthest_point_sampling: batch items {items} have no valid point")
    pts = points.float() if points.dtype in (torch.float16, torch.bfloat16) else points
    pts = torch.where(valid[..., None], pts, torch.zeros_like(pts))  # NaN-free distances
    if start is None:
        current = _first_indices(valid, seed, generator)
    else:
        current = torch.as_tensor(start, device=points.device).long().reshape(B)
    batch = torch.arange(B, device=points.device)
    # Squared distance to the chosen set; -1 keeps invalid points below every valid one.
    dist = torch.where(valid, torch.full((B, N), float("inf"), device=points.device), -1.0)
    out = torch.empty(B, k, dtype=torch.long, device=points.device)
    for i in range(k):
        out[:, i] = current
        d = ((pts - pts[batch, current][:, None, :]) ** 2).sum(dim=-1)
        dist = torch.where(valid, torch.minimum(dist, d), dist)
        current = dist.argmax(dim=1)
    return out


def fps_ratio(
    points: torch.Tensor, ratio: float, valid: torch.Tensor | None = None, seed: int | None = 0
) -> torch.Tensor:
    """farthest_point_sampling with k = max(1, round(N * ratio)), e.g. 0.2 for RLBench."""
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"fps_ratio: ratio must be in (0, 1], got {ratio}")
    k = max(1, round(points.shape[1] * ratio))
    return farthest_point_sampling(points, k, valid=valid, seed=seed)
