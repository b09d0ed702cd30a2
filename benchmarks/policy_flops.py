"""Where a policy's FLOPs go: the backbone, the rest of the context encoding, one denoising step and the
backward pass of a training step, each counted alone (`benchmarks.matmul_flops.flop_counter`), so a
change that adds capability shows what it costs. Only matmul-like work counts (linear layers,
convolutions, attention); normalisations, activations and the loss's elementwise terms count zero.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from benchmarks.matmul_flops import flop_counter


def counted(fn: Callable[[], Any]) -> float:
    """FLOPs that one call of `fn` counts."""
    counter = flop_counter()
    with counter:
        fn()
    return float(counter.get_total_flops())


@dataclass(frozen=True)
class StepFlops:
    """FLOPs of one training step's parts; `forward_other` is the forward's rest (zero when the loss
    calls the denoiser once and its terms are elementwise), `backward` all of the backward pass."""

    backbone: float
    scene: float  # the rest of encode_context: scene tokens, proprioception, conditions, caches
    denoise_step: float  # one call of the denoiser (Policy3D.heads) on the training batch
    forward_other: float
    backward: float

    @property
    def forward(self) -> float:
        return self.backbone + self.scene + self.denoise_step + self.forward_other

    @property
    def total(self) -> float:
        return self.forward + self.backward


def noisy_inputs(model: Any, b: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Noisy position (b, h, A, 3) and 6D rotation (b, h, A, 6) and a step per item, as the denoiser takes
    (FLOPs do not depend on the values)."""
    cfg = model.config
    g = torch.Generator().manual_seed(0)
    shape = (b, cfg.horizon, cfg.n_arms)
    t = torch.full((b,), cfg.diffusion_steps // 2, dtype=torch.long)
    return torch.randn(*shape, 3, generator=g), torch.randn(*shape, 6, generator=g), t


def train_step_flops(model: Any, batch: dict[str, Any]) -> StepFlops:
    """Count a training step of `model` (a Policy3D, left in train mode with no gradients) on `batch`
    part by part, each alone: the backbone's forward, encode_context's (minus the backbone), one heads
    call, the loss's forward (minus those), and the backward of a loss computed outside the count."""
    model.train()
    dev = next(model.parameters()).device
    images = batch["rgb"].to(dev).float().flatten(0, 1)
    backbone = counted(lambda: model.backbone(images))
    encode = counted(lambda: model.encode_context(batch))
    ctx = model.encode_context(batch)
    pos, rot, t = noisy_inputs(model, batch["ee_state"].shape[0])
    denoise = counted(lambda: model.heads(ctx, pos.to(dev), rot.to(dev), t.to(dev)))
    forward = counted(lambda: model.loss(batch))
    loss, _ = model.loss(batch)
    backward = counted(loss.backward)
    model.zero_grad(set_to_none=True)
    return StepFlops(
        backbone=backbone,
        scene=encode - backbone,
        denoise_step=denoise,
        forward_other=forward - encode - denoise,
        backward=backward,
    )


def sampling_flops(model: Any, one: dict[str, Any]) -> tuple[float, float]:
    """(encode_context, one denoising step) FLOPs of sampling one action for the batch `one`."""
    model.eval()
    dev = next(model.parameters()).device
    with torch.no_grad():
        encode = counted(lambda: model.encode_context(one))
        ctx = model.encode_context(one)
        pos, rot, t = noisy_inputs(model, ctx["cond"].shape[0])
        step = counted(lambda: model.denoise(ctx, pos.to(dev), rot.to(dev), t.to(dev)))
    return encode, step
