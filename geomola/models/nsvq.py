"""Noise-substitution vector quantisation (NSVQ, Vali & Bäckström 2022), written from its formula.

Training output: x + ||x - c|| * v / ||v||, v ~ N(0, I), with c the nearest code: the gradient
reaches the encoder through x and the codebook through ||x - c||. Evaluation output: the nearest
codebook row itself. The paper (GeoMoLa, Sec. 3.2) additionally adds the VQ-VAE loss
L_vq = ||sg[f] - c||^2 + beta * ||f - sg[c]||^2; it is returned as written, although NSVQ alone
already trains the codebook.

Dead codes: usage counts accumulate between replacements (summed over DDP ranks); a code unused
in a window is re-seeded from this batch's encoder outputs plus Gaussian jitter at the live codes'
own scale (never an exact copy of a live code). Rank 0 decides and broadcasts, so every rank holds
the same codebook and counts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

from geomola.data.dist_env import is_distributed, world_size


def _dist_on() -> bool:
    """Whether a torch.distributed process group is running with more than one rank."""
    return is_distributed() and world_size() > 1


def perplexity(counts: torch.Tensor | np.ndarray) -> float:
    """exp(entropy) of the code distribution given by counts (K,): 1 for one code, m for m uniform, 0 for none."""
    counts = torch.as_tensor(np.asarray(counts) if not isinstance(counts, torch.Tensor) else counts)
    total = counts.sum()
    if float(total) <= 0:
        return 0.0
    p = counts.double() / total
    nz = p[p > 0]
    return float(torch.exp(-(nz * nz.log()).sum()))


@dataclass
class NSVQOutput:
    """Result of one quantisation: vectors, indices, the VQ loss and batch statistics."""

    quantized: torch.Tensor  # (B, n_s, D)
    indices: torch.Tensor  # (B, n_s) int64
    loss: torch.Tensor  # scalar L_vq
    counts: torch.Tensor  # (K,) code counts of this batch (summed over ranks in training)

    def metrics(self) -> dict:
        """Perplexity and utilisation (fraction of codes used) of this batch."""
        k = self.counts.numel()
        return {"perplexity": perplexity(self.counts), "utilisation": float((self.counts > 0).sum()) / k}


class ReplacementSchedule:
    """When to replace dead codes: every `every` steps while step < until, for (until, every) pairs."""

    def __init__(self, stages: Sequence[Sequence[int]]):
        self.stages = [(int(u), int(e)) for u, e in stages]
        if any(e <= 0 for _, e in self.stages) or self.stages != sorted(self.stages):
            raise ValueError(f"replacement schedule needs increasing until-steps and every > 0: {stages}")

    def should_replace(self, step: int) -> bool:
        """True on the steps (1-based counts of finished optimiser steps) where replacement runs."""
        for until, every in self.stages:
            if step < until:
                return step > 0 and step % every == 0
        return False


class NSVQ(nn.Module):
    """Codebook (K, D) with noise-substitution quantisation, usage tracking and dead-code re-seeding."""

    def __init__(
        self,
        num_codes: int = 64,
        dim: int = 32,
        beta: float = 0.25,
        schedule: Sequence[Sequence[int]] = ((1000, 10), (10000, 100), (50000, 500)),
        jitter: float = 0.1,
    ):
        super().__init__()
        self.num_codes, self.dim, self.beta, self.jitter = num_codes, dim, float(beta), float(jitter)
        self.codebook = nn.Parameter(torch.randn(num_codes, dim) / dim**0.5)
        self.schedule = ReplacementSchedule(schedule)
        self.register_buffer("usage", torch.zeros(num_codes))  # counts since the last replacement
        self.register_buffer("total_usage", torch.zeros(num_codes))  # counts over the whole run
        self._last_inputs: torch.Tensor | None = None

    def nearest(self, flat: torch.Tensor) -> torch.Tensor:
        """Index of the nearest code (squared Euclidean) for each row of flat (N, D)."""
        cb = self.codebook
        d = (flat * flat).sum(1, keepdim=True) - 2.0 * flat @ cb.t() + (cb * cb).sum(1)[None]
        return d.argmin(dim=1)

    def forward(self, x: torch.Tensor, train: bool | None = None) -> NSVQOutput:
        """Quantise x (B, n_s, D): noise substitution when training, exact codes otherwise."""
        train = self.training if train is None else train
        b, n, d = x.shape
        if d != self.dim:
            raise ValueError(f"NSVQ expects vectors of size {self.dim}, got {tuple(x.shape)}")
        flat = x.reshape(-1, d)
        idx = self.nearest(flat.detach())
        code = self.codebook[idx]
        loss = ((flat.detach() - code) ** 2).mean() + self.beta * ((flat - code.detach()) ** 2).mean()
        counts = torch.bincount(idx, minlength=self.num_codes).to(self.usage.dtype)
        if train:
            v = torch.randn_like(flat)
            dist_xc = (flat - code).norm(dim=1, keepdim=True)
            q = flat + dist_xc * v / v.norm(dim=1, keepdim=True).clamp_min(1e-12)
            counts = self._track(counts, flat)
        else:
            q = code
        return NSVQOutput(q.reshape(b, n, d), idx.reshape(b, n), loss, counts)

    @torch.no_grad()
    def _track(self, counts: torch.Tensor, flat: torch.Tensor) -> torch.Tensor:
        """Sum counts over ranks, add them to the usage buffers, keep the batch for re-seeding."""
        counts = counts.clone()
        if _dist_on():
            dist.all_reduce(counts, op=dist.ReduceOp.SUM)
        self.usage += counts
        self.total_usage += counts
        self._last_inputs = flat.detach().clone()
        return counts

    def dead_codes(self) -> int:
        """Codes unused since the last replacement."""
        return int((self.usage == 0).sum())

    def metrics(self) -> dict:
        """Window statistics: dead codes, and the run's code perplexity and utilisation."""
        return {
            "dead_codes": self.dead_codes(),
            "run_perplexity": perplexity(self.total_usage),
            "run_utilisation": float((self.total_usage > 0).sum()) / self.num_codes,
        }

    @torch.no_grad()
    def maybe_replace(self, step: int) -> int:
        """Run `replace_dead_codes` on the schedule's steps with the last training batch; #replaced."""
        if not self.schedule.should_replace(step) or self._last_inputs is None:
            return 0
        return self.replace_dead_codes(self._last_inputs)

    @torch.no_grad()
    def replace_dead_codes(self, candidates: torch.Tensor, generator: torch.Generator | None = None) -> int:
        """Re-seed codes unused since the last call from candidates (N, D) + jitter; reset usage.

        Decided on rank 0 and broadcast, so all ranks end with the same codebook and counts.
        """
        cand = candidates.detach().reshape(-1, self.dim).to(self.codebook)
        dead = self.usage == 0
        n_dead = int(dead.sum()) if cand.shape[0] > 0 else 0
        if n_dead:
            self.codebook.data.copy_(self._reseeded(self.codebook.data, dead, cand, generator))
        if _dist_on():
            dist.broadcast(self.codebook.data, src=0)
        self.usage.zero_()
        return n_dead

    def _reseeded(
        self, cb: torch.Tensor, dead: torch.Tensor, cand: torch.Tensor, generator: torch.Generator | None
    ) -> torch.Tensor:
        """Codebook with dead rows set to random candidates plus jitter, none equal to a live row."""
        cb = cb.clone()
        live = cb[~dead]
        ref = live if live.shape[0] > 1 else cand
        scale = float(ref.std(dim=0).mean()) if ref.shape[0] > 1 else 0.0
        if not scale > 0:
            scale = float(cand.abs().mean()) or 1.0
        n_dead = int(dead.sum())
        if n_dead <= cand.shape[0]:
            pick = torch.randperm(cand.shape[0], generator=generator, device=cand.device)[:n_dead]
        else:
            pick = torch.randint(0, cand.shape[0], (n_dead,), generator=generator, device=cand.device)
        sigma = self.jitter * scale
        new = cand[pick] + sigma * torch.randn(n_dead, self.dim, generator=generator, device=cand.device)
        others = torch.cat([live, new])
        for _ in range(8):  # redraw any row that collides with a live row or another new row
            d = torch.cdist(new, others)
            d[torch.arange(n_dead), live.shape[0] + torch.arange(n_dead)] = float("inf")
            bad = d.min(dim=1).values <= 1e-6 * scale
            if not bool(bad.any()):
                break
            new[bad] = new[bad] + sigma * torch.randn(int(bad.sum()), self.dim, generator=generator, device=cand.device)
            others = torch.cat([live, new])
        cb[dead] = new
        return cb
