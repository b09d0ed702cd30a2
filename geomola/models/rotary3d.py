"""3D rotary relative position encoding and the attention blocks that use it.

The channels of a query/key vector are split in three equal groups for x, y and z; inside each
group consecutive channel pairs are rotated by the angle ``p_axis * omega_i`` with sinusoid
frequencies ``omega_i = 10000^(-2i / group)``. Because a rotation by ``a`` dotted with a rotation
by ``b`` depends only on ``a - b``, the attention logit between two tokens depends on their
features and on the difference of their 3D positions only (``x_q^T M(p_q - p_k) x_k``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class Rotary3D(nn.Module):
    """Cos/sin tables of the 3D rotary encoding for positions (..., 3) and a channel count."""

    def __init__(self, dim: int, base: float = 10000.0, scale: float = 1.0):
        super().__init__()
        if dim % 6 != 0:
            raise ValueError(f"Rotary3D: dim {dim} must be divisible by 6 (3 axes x channel pairs)")
        self.dim = dim
        self.scale = float(scale)
        group = dim // 3
        inv_freq = base ** (-torch.arange(0, group, 2, dtype=torch.float32) / group)
        self.register_buffer("inv_freq", inv_freq, persistent=False)

    def forward(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return (cos, sin), each (..., dim // 2): one angle per rotated channel pair."""
        if positions.shape[-1] != 3:
            raise ValueError(f"Rotary3D: positions must end in 3, got {tuple(positions.shape)}")
        angles = positions.float().unsqueeze(-1) * self.scale * self.inv_freq  # (..., 3, group/2)
        angles = angles.flatten(-2)  # x pairs, then y pairs, then z pairs
        return angles.cos(), angles.sin()


def apply_rotary(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate consecutive channel pairs of x (..., D) by the angles behind cos/sin (..., D/2)."""
    pairs = x.float().unflatten(-1, (-1, 2))
    x0, x1 = pairs[..., 0], pairs[..., 1]
    out = torch.stack((x0 * cos - x1 * sin, x0 * sin + x1 * cos), dim=-1)
    return out.flatten(-2).to(x.dtype)


def rotary_logits(
    q: torch.Tensor, k: torch.Tensor, pos_q: torch.Tensor, pos_k: torch.Tensor, rotary: Rotary3D
) -> torch.Tensor:
    """Attention logits (B, Nq, Nk) of one head after the 3D rotary encoding, scaled by 1/sqrt(D)."""
    cq, sq = rotary(pos_q)
    ck, sk = rotary(pos_k)
    qr, kr = apply_rotary(q, cq, sq), apply_rotary(k, ck, sk)
    return qr @ kr.transpose(-1, -2) / math.sqrt(q.shape[-1])


class MultiHeadAttention(nn.Module):
    """Multi-head attention; with positions given, q and k get the 3D rotary encoding after projection."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0, kv_dim: int | None = None):
        super().__init__()
        if dim % num_heads != 0 or (dim // num_heads) % 2 != 0:
            raise ValueError(f"MultiHeadAttention: dim {dim} must split into {num_heads} heads of even size")
        self.dim, self.num_heads, self.dropout = dim, num_heads, float(dropout)
        kv_dim = dim if kv_dim is None else kv_dim
        self.q_proj = nn.Linear(dim, dim)
        self.k_proj = nn.Linear(kv_dim, dim)
        self.v_proj = nn.Linear(kv_dim, dim)
        self.out_proj = nn.Linear(dim, dim)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        return x.unflatten(-1, (self.num_heads, -1)).transpose(1, 2)  # (B, H, N, Dh)

    def project_kv(
        self, context: torch.Tensor, rope_k: tuple[torch.Tensor, torch.Tensor] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys (rotary-encoded when rope_k is given) and values (B, H, M, Dh) of a context (B, M, D):
        computed once, they serve every query of a context that does not change (a sampler's steps)."""
        k = self.k_proj(context)
        if rope_k is not None:
            k = apply_rotary(k, *rope_k)
        return self._heads(k), self._heads(self.v_proj(context))

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor | None = None,
        key_valid: torch.Tensor | None = None,
        rope_q: tuple[torch.Tensor, torch.Tensor] | None = None,
        rope_k: tuple[torch.Tensor, torch.Tensor] | None = None,
        kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Attend from x (B, N, D) to context (default x), or to the keys and values `kv` that
        `project_kv` made of it; key_valid (B, M) marks usable keys."""
        q = self.q_proj(x)
        if rope_q is not None:
            q = apply_rotary(q, *rope_q)
        k, v = self.project_kv(x if context is None else context, rope_k) if kv is None else kv
        mask = None if key_valid is None else key_valid[:, None, None, :]
        out = F.scaled_dot_product_attention(
            self._heads(q), k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        return self.out_proj(out.transpose(1, 2).flatten(-2))
