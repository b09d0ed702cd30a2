"""VAEs: normalisation to and from metres, masked loss, RGB -> pointmap init, latent stats, metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from geomola.errors import InputError
from geomola.models.pretrain_presets import VAEConfig
from geomola.models.vae import (
    PointmapNormalizer,
    build_vae,
    calibrate_latent_stats,
    chamfer_mm,
    init_pointmap_vae_from_rgb,
    input_to_pointmap,
    input_to_rgb,
    load_diffusers_vae,
    pointmap_error_mm,
    pointmap_to_input,
    psnr,
    rgb_to_input,
    save_vae,
)

torch.set_num_threads(1)
TINY = VAEConfig(
    block_out_channels=(8, 16), layers_per_block=1, latent_channels=4, norm_num_groups=4, mid_block_attention=False
)


def tiny_vae(seed: int = 0):
    torch.manual_seed(seed)
    return build_vae(TINY, sample_size=16)


def test_normalizer_known_values_and_round_trip():
    norm = PointmapNormalizer(lo=(0.0, 0.0, 0.0), hi=(2.0, 4.0, 1.0))
    pts = torch.tensor([[1.0, 2.0, 0.5], [2.0, 4.0, 1.0], [0.0, 0.0, 0.0], [float("nan"), 1.0, 1.0]])
    x, valid = norm.normalize(pts)
    torch.testing.assert_close(x[:3], torch.tensor([[0.0, 0, 0], [1, 1, 1], [-1, -1, -1]]))
    assert valid.tolist() == [True, True, True, False]
    assert torch.equal(x[3], torch.zeros(3))
    torch.testing.assert_close(norm.denormalize(x[:3]), pts[:3])


def test_normalizer_matches_the_window_dataset():
    from geomola.data.windows import normalize_points

    lo, hi = (-0.5, -1.0, 0.7), (0.6, 1.2, 1.9)
    pts = np.random.default_rng(0).uniform(-0.4, 1.0, (50, 3)).astype(np.float32)
    ref = normalize_points(pts, lo, hi, clip=False)
    ours, _ = PointmapNormalizer(lo, hi).normalize(torch.from_numpy(pts))
    np.testing.assert_allclose(ours.numpy(), ref, atol=1e-6)


def test_image_layout_helpers():
    rgb = torch.tensor([[[[0, 255, 51]]]], dtype=torch.uint8)  # (1, 1, 1, 3) H W C
    x = rgb_to_input(rgb)
    assert x.shape == (1, 3, 1, 1)
    torch.testing.assert_close(x.flatten(), torch.tensor([-1.0, 1.0, -0.6]))
    torch.testing.assert_close(input_to_rgb(x).flatten(), torch.tensor([0.0, 1.0, 0.2]))
    norm = PointmapNormalizer((0, 0, 0), (1, 1, 1))
    pm = torch.rand(2, 4, 5, 3)
    pm[0, 1, 2] = float("nan")
    xin, valid = pointmap_to_input(pm, norm)
    assert xin.shape == (2, 3, 4, 5) and valid.shape == (2, 1, 4, 5) and not valid[0, 0, 1, 2]
    back = input_to_pointmap(xin, norm)
    torch.testing.assert_close(back[valid[:, 0]], pm[valid[:, 0]])


def test_masked_loss_ignores_invalid_pixels():
    vae = tiny_vae()
    x = torch.rand(2, 3, 16, 16) * 2 - 1
    valid = torch.rand(2, 1, 16, 16) > 0.4
    loss_a, _ = vae.reconstruction_loss(x, valid, generator=torch.Generator().manual_seed(5))
    x2 = torch.where(valid, x, torch.randn_like(x) * 100)  # garbage where invalid
    loss_b, _ = vae.reconstruction_loss(x2, valid, generator=torch.Generator().manual_seed(5))
    assert loss_a.item() == loss_b.item()
    x3 = x.clone()
    i = torch.nonzero(valid[0, 0])[0]
    x3[0, :, i[0], i[1]] += 1.0  # a valid pixel does count
    loss_c, _ = vae.reconstruction_loss(x3, valid, generator=torch.Generator().manual_seed(5))
    assert loss_c.item() != loss_a.item()


def test_pointmap_vae_starts_from_rgb_weights():
    rgb = tiny_vae(1)
    pm = init_pointmap_vae_from_rgb(rgb)
    a, b = rgb.state_dict(), pm.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        if k.startswith("vae."):
            assert torch.equal(a[k], b[k]), k
    with torch.no_grad():
        next(pm.parameters()).add_(1.0)  # separate storage: training one leaves the other
    assert not torch.equal(next(pm.parameters()), next(rgb.parameters()))


def test_calibrated_latents_are_standardised():
    vae = tiny_vae(2)
    data = [(torch.rand(4, 3, 16, 16) * 2 - 1, None) for _ in range(3)]
    calibrate_latent_stats(vae, data)
    z = torch.cat([vae.encode(x) for x, _ in data])
    assert abs(z.mean().item()) < 1e-4
    assert z.std(unbiased=False).item() == pytest.approx(1.0, abs=1e-3)
    # decode inverts the standardisation: same image as decoding the raw posterior mode
    raw = vae.posterior(data[0][0]).mode()
    torch.testing.assert_close(vae.decode(vae.encode(data[0][0])), vae.vae.decode(raw).sample, atol=1e-4, rtol=1e-4)


def test_save_and_load_round_trip(tmp_path):
    vae = tiny_vae(3)
    vae.latent_shift.fill_(0.25)
    vae.latent_scale.fill_(3.0)
    save_vae(vae, tmp_path / "pm")
    assert (tmp_path / "pm" / "diffusion_pytorch_model.safetensors").is_file()
    loaded = load_diffusers_vae(tmp_path / "pm", TINY)
    assert loaded.latent_scale.item() == 3.0 and loaded.latent_shift.item() == 0.25
    x = torch.rand(1, 3, 16, 16)
    torch.testing.assert_close(loaded.reconstruct(x), vae.reconstruct(x))
    # a pipeline folder with the VAE in vae/ works too (as for Stable Video Diffusion)
    save_vae(vae, tmp_path / "svd" / "vae")
    assert load_diffusers_vae(tmp_path / "svd").latent_scale.item() == 3.0


def test_load_errors_name_the_folder(tmp_path):
    with pytest.raises(InputError, match="not a diffusers VAE"):
        load_diffusers_vae(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"_class_name": "UNet2DModel"}))
    with pytest.raises(InputError, match="unsupported VAE class"):
        load_diffusers_vae(tmp_path)


def test_vae_training_lowers_the_masked_loss():
    vae = tiny_vae(4)
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, 16), torch.linspace(-1, 1, 16), indexing="ij")
    x = torch.stack([xx, yy, 0.3 * xx * yy])[None].repeat(4, 1, 1, 1)  # smooth "pointmaps"
    valid = torch.ones(4, 1, 16, 16, dtype=torch.bool)
    valid[:, :, :4] = False
    losses = []
    for _ in range(40):
        loss, m = vae.reconstruction_loss(x, valid, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(m["rec"])
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])


def test_pointmap_error_in_mm_over_valid_pixels():
    tgt = torch.zeros(2, 3, 3, 3)
    pred = tgt + torch.tensor([0.003, 0.004, 0.0])  # 5 mm everywhere
    valid = torch.ones(2, 3, 3, dtype=torch.bool)
    valid[0, 0, 0] = False
    pred[0, 0, 0] = 10.0  # a huge error on an invalid pixel
    e = pointmap_error_mm(pred, tgt, valid)
    assert e["median_mm"] == pytest.approx(5.0, rel=1e-5)
    assert e["p90_mm"] == pytest.approx(5.0, rel=1e-5)
    assert e["l1_mm"] == pytest.approx(7.0 / 3.0, rel=1e-5)
    tgt[1, 2, 2] = float("nan")  # NaN targets are never counted either
    assert pointmap_error_mm(pred, tgt, valid)["mean_mm"] == pytest.approx(5.0, rel=1e-5)


def test_chamfer_and_psnr_known_answers():
    grid = torch.stack(torch.meshgrid(torch.arange(4.0), torch.arange(4.0), indexing="ij"), -1)
    a = torch.cat([grid, torch.zeros(4, 4, 1)], -1)  # points 1 m apart on a plane
    b = a + torch.tensor([0.0, 0.0, 0.01])  # lifted by 1 cm
    ones = torch.ones(4, 4, dtype=torch.bool)
    assert chamfer_mm(a, ones, b, ones) == pytest.approx(10.0, rel=1e-4)
    assert chamfer_mm(a, ones, a, ones) == 0.0
    assert chamfer_mm(a, ones, a, ones, max_points=5) == 0.0  # one pixel subset for both maps
    half = ones.clone()
    half[:, 2:] = False  # b restricted to x < 2: a's points at x = 2, 3 are 1 and 2 m from it
    assert chamfer_mm(a, ones, a, half) == pytest.approx((0 + 0 + 1000 + 2000) / 4 / 2, rel=1e-4)
    t = torch.full((2, 8, 8, 3), 0.5)
    assert psnr(t + 0.1, t) == pytest.approx(20.0, rel=1e-4)


@pytest.mark.parametrize(
    "text, problem",
    [
        ("{not json", "unreadable latent statistics"),
        ("[1, 2]", "expected a JSON object"),
        ('{"shift": 0.1}', "scale is None"),
        ('{"shift": "0.1", "scale": 2.0}', "shift is '0.1'"),
        ('{"shift": 0.1, "scale": 0.0}', "a scale must be positive"),
        ('{"shift": 0.1, "scale": 2.0, "lowpass_channels": 2}', "lowpass_channels is 2"),
        ('{"shift": 0.1, "scale": 2.0, "lowpass_channels": 1}', "lowpass_shift is None"),
    ],
)
def test_a_hand_edited_stats_file_is_refused_by_name(tmp_path, text, problem):
    save_vae(tiny_vae(3), tmp_path / "pm")
    stats = tmp_path / "pm" / "geomola_latent_stats.json"
    stats.write_text(text)
    with pytest.raises(InputError, match=problem) as info:
        load_diffusers_vae(tmp_path / "pm", TINY)
    assert str(stats) in str(info.value)
