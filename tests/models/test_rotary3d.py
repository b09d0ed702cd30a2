"""3D rotary encoding: relative in position (shift invariant), sensitive to a moved point."""

from __future__ import annotations

import math

import pytest
import torch

from geomola.models.rotary3d import MultiHeadAttention, Rotary3D, apply_rotary, rotary_logits


def _data(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(2, 5, 24, generator=g)
    k = torch.randn(2, 7, 24, generator=g)
    pq = torch.rand(2, 5, 3, generator=g) * 2 - 1
    pk = torch.rand(2, 7, 3, generator=g) * 2 - 1
    return q, k, pq, pk


def test_logits_unchanged_by_a_common_shift():
    rot = Rotary3D(24)
    q, k, pq, pk = _data()
    shift = torch.tensor([0.37, -1.2, 2.5])
    a = rotary_logits(q, k, pq, pk, rot)
    b = rotary_logits(q, k, pq + shift, pk + shift, rot)
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_logits_change_when_one_point_moves():
    rot = Rotary3D(24)
    q, k, pq, pk = _data()
    moved = pk.clone()
    moved[0, 3] += torch.tensor([0.5, 0.0, 0.0])
    a = rotary_logits(q, k, pq, pk, rot)
    b = rotary_logits(q, k, pq, moved, rot)
    diff = (a - b).abs()
    assert diff[0, :, 3].min() > 1e-4  # every query's logit to the moved key changed
    mask = torch.ones_like(diff, dtype=torch.bool)
    mask[0, :, 3] = False
    assert diff[mask].max() < 1e-5  # nothing else did


def test_zero_position_is_identity_and_known_angle():
    rot = Rotary3D(6)  # one channel pair per axis, frequency 1
    x = torch.tensor([[1.0, 0.0, 1.0, 0.0, 1.0, 0.0]])
    cos, sin = rot(torch.zeros(1, 3))
    torch.testing.assert_close(apply_rotary(x, cos, sin), x)
    cos, sin = rot(torch.tensor([[math.pi / 2, math.pi, 0.0]]))
    out = apply_rotary(x, cos, sin)
    torch.testing.assert_close(out, torch.tensor([[0.0, 1.0, -1.0, 0.0, 1.0, 0.0]]), atol=1e-6, rtol=0)


def test_self_attention_layer_is_translation_invariant():
    torch.manual_seed(0)
    attn = MultiHeadAttention(24, 4).eval()
    rot = Rotary3D(24)
    x = torch.randn(2, 6, 24)
    pos = torch.rand(2, 6, 3)
    valid = torch.ones(2, 6, dtype=torch.bool)
    valid[1, 4:] = False
    out_a = attn(x, key_valid=valid, rope_q=rot(pos), rope_k=rot(pos))
    shifted = rot(pos + torch.tensor([3.0, -2.0, 0.5]))
    out_b = attn(x, key_valid=valid, rope_q=shifted, rope_k=shifted)
    torch.testing.assert_close(out_a, out_b, atol=1e-5, rtol=1e-5)


def test_rejects_bad_sizes():
    with pytest.raises(ValueError, match="divisible by 6"):
        Rotary3D(20)
    with pytest.raises(ValueError, match="even size"):
        MultiHeadAttention(30, 2)
