"""The one timestep embedding every denoiser uses: [cos, sin] of k * 10000^(-i/half), against hand values."""

import math

import torch

from geomola.models.diffusion_common import timestep_embedding


def test_step_zero_is_cosines_of_zero_then_sines_of_zero():
    emb = timestep_embedding(torch.tensor([0]), 6)
    assert torch.equal(emb, torch.tensor([[1.0, 1.0, 1.0, 0.0, 0.0, 0.0]]))


def test_known_values_and_odd_width_padding():
    emb = timestep_embedding(torch.tensor([2, 5]), 5)  # half = 2: frequencies 1 and 10000^(-1/2) = 0.01
    for row, k in zip(emb, (2, 5)):
        expected = [math.cos(k), math.cos(0.01 * k), math.sin(k), math.sin(0.01 * k), 0.0]
        assert torch.allclose(row, torch.tensor(expected), atol=1e-6)
