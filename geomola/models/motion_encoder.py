"""The motion encoder phi(o^t, l): RGB-D patches and instruction tokens -> n_s query features.

The paper uses a Mini-GPT vision-language model; this is a from-scratch stand-in of the same
interface. An "RGB-D patch" here is a patch of 7 channels: RGB in [-1, 1], the world-frame
pointmap normalised to [-1, 1] by the scene box (0 where invalid), and the valid mask. The
pointmap carries depth and the camera geometry at once, so views from different cameras share one
frame. n_s learned queries, the patch tokens of every view (plus a view embedding) and the
instruction tokens go through one transformer; the queries' outputs, projected to the codebook
dimension, are f^t.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from geomola.models.pretrain_presets import EncoderConfig

IN_CHANNELS = 7  # rgb (3) + normalised pointmap xyz (3) + valid mask (1)


class MotionEncoder(nn.Module):
    """phi: (rgb, pointmap, valid) of the current frame per view + text tokens -> (B, n_s, code_dim)."""

    def __init__(
        self, cfg: EncoderConfig, image_size: tuple[int, int], n_views: int, code_dim: int, text_dim: int | None
    ):
        super().__init__()
        h, w = image_size
        p = cfg.patch_size
        if h % p or w % p:
            raise ValueError(f"image size {image_size} is not a multiple of patch size {p}")
        self.n_queries = cfg.n_queries
        self.patch = nn.Conv2d(IN_CHANNELS, cfg.hidden, kernel_size=p, stride=p)
        self.pos = nn.Parameter(torch.randn((h // p) * (w // p), cfg.hidden) * 0.02)
        self.view = nn.Parameter(torch.zeros(n_views, cfg.hidden))
        self.queries = nn.Parameter(torch.randn(cfg.n_queries, cfg.hidden) * 0.02)
        self.text_proj = nn.Linear(text_dim, cfg.hidden) if text_dim else None
        self.text_type = nn.Parameter(torch.zeros(cfg.hidden)) if text_dim else None
        layer = nn.TransformerEncoderLayer(
            cfg.hidden,
            cfg.heads,
            int(cfg.hidden * cfg.mlp_ratio),
            dropout=cfg.dropout,
            batch_first=True,
            norm_first=True,
            activation="gelu",
        )
        self.blocks = nn.TransformerEncoder(layer, cfg.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(cfg.hidden)
        self.out = nn.Linear(cfg.hidden, code_dim)

    def patch_tokens(self, rgb: torch.Tensor, pointmap: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """(B, V, C, H, W) inputs -> (B, V * n_patches, hidden) tokens with position and view."""
        b, v = rgb.shape[:2]
        x = torch.cat([rgb, pointmap * valid, valid.to(rgb.dtype) * 2.0 - 1.0], dim=2)
        t = self.patch(x.flatten(0, 1)).flatten(2).transpose(1, 2)  # (B*V, N, hidden)
        t = t + self.pos[None]
        t = t.reshape(b, v, *t.shape[1:]) + self.view[None, :v, None]
        return t.flatten(1, 2)

    def forward(
        self,
        rgb: torch.Tensor,
        pointmap: torch.Tensor,
        valid: torch.Tensor,
        text: torch.Tensor | None = None,
        text_pad: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """f^t (B, n_s, code_dim) from the current frame of each view and the instruction tokens."""
        b = rgb.shape[0]
        parts = [self.queries[None].expand(b, -1, -1), self.patch_tokens(rgb, pointmap, valid)]
        pad = [torch.zeros(b, parts[0].shape[1] + parts[1].shape[1], dtype=torch.bool, device=rgb.device)]
        if self.text_proj is not None:
            if text is None:
                raise ValueError("this motion encoder was built with instruction tokens; pass text")
            parts.append(self.text_proj(text) + self.text_type)
            pad.append(
                text_pad if text_pad is not None else torch.zeros(text.shape[:2], dtype=torch.bool, device=rgb.device)
            )
        h = self.blocks(torch.cat(parts, 1), src_key_padding_mask=torch.cat(pad, 1))
        return self.out(self.norm(h[:, : self.n_queries]))
