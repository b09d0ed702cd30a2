"""The pointmap VAE's low-pass grid: cell means by hand, the level passed through exactly, saved and checked."""

from __future__ import annotations

import pytest
import torch

from geomola.errors import InputError
from geomola.models.lowpass import lowpass_grid, upsample_grid
from geomola.models.vae import (
    build_vae,
    calibrate_latent_stats,
    check_lowpass,
    init_pointmap_vae_from_rgb,
    load_diffusers_vae,
    save_vae,
)
from tests.models.test_vae import TINY  # the same 16-pixel, 2-level VAE


def lowpass_vae(channels: int = 1, seed: int = 0):
    torch.manual_seed(seed)
    return build_vae(TINY, sample_size=16, lowpass_channels=channels)


def test_grid_is_each_cells_valid_mean_and_an_empty_cell_takes_the_frames_mean():
    x = torch.tensor([[1.0, 3.0, 5.0, 7.0], [1.0, 3.0, 9.0, 9.0], [0.0, 0.0, 2.0, 2.0], [0.0, 0.0, 2.0, 4.0]])
    valid = torch.ones(4, 4, dtype=torch.bool)
    valid[2:, :2] = False  # the bottom-left cell has no valid pixel
    valid[0, 3] = False  # the 7 is not counted
    grid = lowpass_grid(x.view(1, 1, 4, 4), valid.view(1, 1, 4, 4), 2, 1)[0, 0]
    frame_mean = (1 + 3 + 5 + 1 + 3 + 9 + 9 + 2 + 2 + 2 + 4) / 11
    expect = torch.tensor([[2.0, (5 + 9 + 9) / 3], [frame_mean, 2.5]])
    torch.testing.assert_close(grid, expect)
    up = upsample_grid(torch.full((1, 1, 2, 2), 0.25), 2, 3)
    assert up.shape == (1, 3, 4, 4) and torch.allclose(up, torch.tensor(0.25))  # one channel fills three


def test_the_latent_ends_with_the_standardised_grid():
    vae = lowpass_vae().eval()
    vae.lowpass_shift.fill_(0.5)
    vae.lowpass_scale.fill_(2.0)
    x = torch.rand(2, 3, 16, 16) * 2 - 1
    x[:, 1:] = x[:, :1]  # a range input: one value on all three channels
    z = vae.encode(x)
    assert vae.latent_channels == 5 and z.shape == (2, 5, 8, 8)
    torch.testing.assert_close(z[:, 4:], (lowpass_grid(x, None, 2, 1) - 0.5) * 2.0)


def test_a_shifted_scene_decodes_shifted_by_exactly_as_much():
    """The level passes through the grid unlearned: two flat frames at different distances leave the
    same (zero) residual, so an untrained VAE decodes them apart by exactly their difference."""
    vae = lowpass_vae().eval()
    near, far = torch.full((1, 3, 16, 16), -0.4), torch.full((1, 3, 16, 16), 0.3)
    with torch.no_grad():
        gap = vae.reconstruct(far) - vae.reconstruct(near)
    torch.testing.assert_close(gap, torch.full_like(gap, 0.7), atol=1e-5, rtol=0)
    torch.manual_seed(0)
    plain = build_vae(TINY, sample_size=16).eval()  # without the grid the level goes through the VAE
    with torch.no_grad():
        assert float((plain.reconstruct(far) - plain.reconstruct(near) - 0.7).abs().max()) > 0.1


def test_the_loss_is_on_the_residual():
    vae = lowpass_vae()
    flat, zero = torch.full((2, 3, 16, 16), 0.6), torch.zeros(2, 3, 16, 16)
    g = torch.Generator().manual_seed(1)
    loss_flat, _ = vae.reconstruction_loss(flat, generator=g)
    g = torch.Generator().manual_seed(1)
    loss_zero, _ = vae.reconstruction_loss(zero, generator=g)
    torch.testing.assert_close(loss_flat, loss_zero)  # a flat frame's residual is zero


def test_calibration_standardises_the_grid_and_the_vae_keeps_it_through_save_and_load(tmp_path):
    vae = lowpass_vae()
    x = torch.rand(4, 3, 16, 16) * 0.5 + 0.2
    x[:, 1:] = x[:, :1]
    calibrate_latent_stats(vae, [(x, None)])
    grid = lowpass_grid(x, None, 2, 1).double()
    assert float(vae.lowpass_shift) == pytest.approx(float(grid.mean()), rel=1e-5)
    assert float(vae.lowpass_scale) == pytest.approx(1.0 / float(grid.std(unbiased=False)), rel=1e-4)
    z = vae.encode(x)[:, 4:]
    assert abs(float(z.mean())) < 1e-4 and float(z.std(unbiased=False)) == pytest.approx(1.0, rel=1e-3)

    back = load_diffusers_vae(save_vae(vae, tmp_path / "pm"), TINY)
    assert back.lowpass_channels == 1 and float(back.lowpass_scale) == pytest.approx(float(vae.lowpass_scale))
    torch.testing.assert_close(back.encode(x), vae.encode(x))
    with pytest.raises(InputError, match="low-pass grid of 1 channel"):
        check_lowpass(back, 0, tmp_path / "pm")
    plain = load_diffusers_vae(save_vae(build_vae(TINY, sample_size=16), tmp_path / "plain"), TINY)
    assert plain.lowpass_channels == 0 and "lowpass_shift" not in plain.state_dict()  # older weights' keys


def test_a_pointmap_vae_started_from_the_rgb_vae_gets_its_grid():
    rgb = build_vae(TINY, sample_size=16)
    pm = init_pointmap_vae_from_rgb(rgb, lowpass_channels=3)
    assert pm.lowpass_channels == 3 and pm.latent_channels == 7 and rgb.lowpass_channels == 0
    x = torch.rand(1, 3, 16, 16)
    assert pm.encode(x).shape == (1, 7, 8, 8)
    with pytest.raises(ValueError, match="lowpass_channels"):
        build_vae(TINY, lowpass_channels=2)


def test_only_the_pointmap_vae_gets_a_grid_and_its_channels_follow_the_input():
    from geomola.models.pointmap_coding import lowpass_channels
    from geomola.models.pretrain_presets import LatentModelConfig

    on = LatentModelConfig(pointmap_input="range", pointmap_lowpass=True)
    assert lowpass_channels(on) == 1 and lowpass_channels(on, "rgb") == 0
    assert lowpass_channels(LatentModelConfig(pointmap_input="xyz", pointmap_lowpass=True)) == 3
    assert lowpass_channels(LatentModelConfig(pointmap_input="range")) == 0
