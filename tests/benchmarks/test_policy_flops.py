"""The policy benchmark's FLOP counting: CPU attention counted, a training step's parts add up to its total."""

from __future__ import annotations

import pytest
import torch

from benchmarks.matmul_flops import measure_step_flops
from benchmarks.policy_flops import counted, train_step_flops
from geomola.models.policy import Policy3D
from geomola.models.rotary3d import MultiHeadAttention
from tests.models.test_policy import make_batch, tiny


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)


def test_cpu_attention_is_counted():
    b, n, d = 2, 10, 24
    attn = MultiHeadAttention(d, 4)
    x = torch.randn(b, n, d, requires_grad=True)
    projections = 4 * 2 * b * n * d * d  # q, k, v and out: one (b n) x d x d matmul each
    scores = 2 * 2 * b * n * n * d  # q k^T and weights @ v over all heads
    assert counted(lambda: attn(x)) == projections + scores
    # backward: two matmuls per projection (input and weight gradients), five for the attention
    assert measure_step_flops(lambda: attn(x).sum().backward()) == 3 * projections + scores + 5 * scores // 2


def test_training_step_parts_add_up_to_the_counted_step():
    torch.manual_seed(0)
    model = Policy3D(tiny())
    batch = make_batch(b=2, size=64)
    parts = train_step_flops(model, batch)
    # the tiny CNN at 64x64, stride 4: 3->32 (s2) and 32->32 at 32x32, 32->64 (s2) and 64->64 at 16x16,
    # then the 1x1 projection 64->48 at 16x16; 2 FLOPs per multiply-add, per image
    macs = 32 * 32 * 32 * (3 * 9 + 32 * 9) + 16 * 16 * 64 * (32 * 9 + 64 * 9) + 16 * 16 * 48 * 64
    assert parts.backbone == 2 * 2 * macs
    assert parts.forward_other == 0  # the loss's counted work is the context and one denoiser call
    assert parts.scene > 0 and parts.denoise_step > 0 and parts.backward > parts.forward
    whole = counted(lambda: model.loss(batch)[0].backward())
    assert parts.total == pytest.approx(whole, rel=1e-9)
