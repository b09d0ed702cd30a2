"""The stage-2 motion-latent model: branches and ablations, training, codes, sampled futures."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from geomola.errors import ConfigError, InputError
from geomola.models.latent_model import LatentModel
from geomola.models.pretrain_presets import (
    CodebookConfig,
    DiffusionConfig,
    EncoderConfig,
    LatentModelConfig,
    TextConfig,
    VAEConfig,
    check_latent_config,
    config_from_dict,
    config_to_dict,
    get_preset,
)
from geomola.models.text import WordTokenizer
from geomola.models.vae import PointmapNormalizer, input_to_pointmap

torch.set_num_threads(1)
S, W, B = 16, 2, 3
INSTR = ["open the drawer", "close the drawer", "push the button"]
LO, HI = (-0.5, -0.5, 0.0), (0.5, 0.5, 1.0)


def tiny_cfg(branches=("pointmap", "rgb"), text: str = "builtin") -> LatentModelConfig:
    return LatentModelConfig(
        image_size=(S, S),
        window=W,
        branches=branches,
        bounds_lo=LO,
        bounds_hi=HI,
        vae=VAEConfig(block_out_channels=(8, 16), layers_per_block=1, norm_num_groups=4, mid_block_attention=False),
        encoder=EncoderConfig(patch_size=8, hidden=32, depth=1, heads=2, mlp_ratio=2.0, n_queries=4),
        codebook=CodebookConfig(num_codes=8, code_dim=8, replace_schedule=((100, 10),)),
        diffusion=DiffusionConfig(
            hidden=32,
            depth=1,
            heads=2,
            mlp_ratio=2.0,
            latent_patch=4,
            train_timesteps=50,
            inference_steps=5,
            beta_schedule="linear",
            beta_start=1e-4,
            beta_end=0.02,
        ),
        text=TextConfig(
            kind=text, dim=16, depth=1, heads=2, max_len=8, stored_dim=6, vocab=WordTokenizer.from_texts(INSTR).vocab()
        ),
    )


def build(branches=("pointmap", "rgb"), text="builtin", seed=0) -> LatentModel:
    torch.manual_seed(seed)
    return LatentModel.from_config(tiny_cfg(branches, text))


def window_batch(seed: int = 0, shift: float = 0.0) -> dict:
    """A FrameWindowDataset-shaped batch; with shift, the scene moves +shift m in x per frame."""
    g = torch.Generator().manual_seed(seed)
    norm = PointmapNormalizer(LO, HI)
    base = torch.rand(B, 1, S, S, 3, generator=g) * 0.6 - 0.3
    base[..., 2] += 0.5
    t = torch.arange(2 * W, dtype=torch.float32).reshape(1, -1, 1, 1, 1)
    metres = (
        base + t * torch.tensor([shift, 0.0, 0.0])
        if shift
        else base + 0.02 * torch.randn(B, 2 * W, S, S, 3, generator=g)
    )
    metres[:, :, :3, :3] = float("nan")  # an invalid corner
    pm, valid = norm.normalize(metres)
    pm, valid = pm.permute(0, 1, 4, 2, 3), valid[:, :, None]
    rgb = torch.rand(B, 2 * W, 3, S, S, generator=g) * 2 - 1
    return {
        "rgb_past": rgb[:, :W],
        "rgb_future": rgb[:, W:],
        "pointmap_past": pm[:, :W],
        "pointmap_future": pm[:, W:],
        "valid_past": valid[:, :W],
        "valid_future": valid[:, W:],
        "pad_past": torch.ones(B, W, dtype=torch.bool),
        "pad_future": torch.ones(B, W, dtype=torch.bool),
        "instruction": INSTR[:B],
        "lang_embedding": torch.randn(B, 6, generator=g),
    }


def test_both_branches_have_parameters_and_loss_terms():
    m = build()
    names = [n for n, _ in m.named_parameters()]
    assert any(n.startswith("branches.pointmap.") for n in names)
    assert any(n.startswith("branches.rgb.") for n in names)
    loss, metrics = m.loss(window_batch())
    assert {"loss_pointmap", "loss_rgb", "loss_vq", "perplexity", "utilisation", "dead_codes"} <= set(metrics)
    assert metrics["loss"] == pytest.approx(
        metrics["loss_pointmap"] + metrics["loss_rgb"] + metrics["loss_vq"], rel=1e-5
    )
    assert all(not p.requires_grad for p in m.vaes.parameters())


@pytest.mark.parametrize("keep,drop", [("pointmap", "rgb"), ("rgb", "pointmap")])
def test_ablation_removes_the_branch(keep, drop):
    full, abl = build(), build((keep,))
    names = [n for n, _ in abl.named_parameters()] + list(abl.state_dict())
    assert not any(n.startswith((f"branches.{drop}", f"vaes.{drop}")) for n in names)
    n_full = sum(p.numel() for p in full.trainable_parameters())
    n_abl = sum(p.numel() for p in abl.trainable_parameters())
    n_branch = sum(p.numel() for p in full.branches[drop].parameters())
    assert n_full - n_abl == n_branch
    loss, metrics = abl.loss(window_batch())
    assert f"loss_{drop}" not in metrics and f"loss_{keep}" in metrics
    assert metrics["loss"] == pytest.approx(metrics[f"loss_{keep}"] + metrics["loss_vq"], rel=1e-5)
    pred = abl.eval().predict_future(window_batch(), steps=2)
    assert drop not in pred and keep in pred


def test_bad_branch_names_are_config_errors():
    with pytest.raises(ConfigError):
        build(("depth",))
    with pytest.raises(ConfigError):
        build(())


def test_loss_falls_on_a_tiny_batch():
    m = build(seed=1)
    batch = window_batch(1)
    opt = torch.optim.Adam(m.trainable_parameters(), lr=5e-3)
    torch.manual_seed(0)
    losses, diffusion = [], []
    for step in range(1, 31):
        loss, metrics = m.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        m.on_train_step_end(step)
        losses.append(metrics["loss"])
        diffusion.append(metrics["loss_pointmap"] + metrics["loss_rgb"])
    assert np.mean(losses[-6:]) < 0.8 * np.mean(losses[:6])
    assert np.mean(diffusion[-6:]) < 0.9 * np.mean(diffusion[:6])  # not only L_vq falls


def test_gradients_reach_encoder_text_codebook_and_denoisers():
    m = build()
    opt = torch.optim.SGD(m.trainable_parameters(), lr=0.1)
    for _ in range(2):  # adaLN-zero: past the first step the gradient reaches every layer
        opt.zero_grad()
        loss, _ = m.loss(window_batch())
        loss.backward()
        opt.step()
    for part in (m.encoder.patch, m.text.embed, m.branches["pointmap"].denoiser.inp, m.branches["rgb"].denoiser.inp):
        assert part.weight.grad is not None and part.weight.grad.abs().sum() > 0
    assert m.nsvq.codebook.grad.abs().sum() > 0


def test_encode_codes_are_the_nearest_codebook_rows():
    m = build().eval()
    batch = window_batch()
    idx = m.encode_codes(batch)
    assert idx.shape == (B, 4) and idx.dtype == torch.long and 0 <= idx.min() and idx.max() < 8
    f = m.features(m.window_batch(batch))
    brute = torch.cdist(f.reshape(-1, 8), m.nsvq.codebook.detach()).argmin(1).reshape(B, 4)
    assert torch.equal(idx, brute)
    assert torch.equal(m.code_vectors(idx)[0, 0], m.nsvq.codebook[idx[0, 0]])


def test_predicted_future_shapes_and_metres():
    m = build().eval()
    batch = window_batch()
    g = torch.Generator().manual_seed(0)
    out = m.predict_future(batch, steps=3, generator=g)
    assert out["codes"].shape == (B, 4)
    assert out["pointmap/latents"].shape == (B, 1, W, 4, S // 2, S // 2)
    assert out["pointmap"].shape == (B, 1, W, S, S, 3) and out["rgb"].shape == (B, 1, W, S, S, 3)
    assert 0 <= out["rgb"].min() and out["rgb"].max() <= 1
    # units: the pointmap output is the VAE decode mapped back by the scene box, in metres
    dec = m.vaes["pointmap"].decode_frames(out["pointmap/latents"]).movedim(-3, -1)
    lo, hi = torch.tensor(LO), torch.tensor(HI)
    torch.testing.assert_close(out["pointmap"], (dec + 1) * 0.5 * (hi - lo) + lo)
    # given codes are used as given, and sampling is reproducible with a generator
    codes = torch.zeros(B, 4, dtype=torch.long)
    a = m.predict_future(batch, codes=codes, steps=3, generator=torch.Generator().manual_seed(1))
    b = m.predict_future(batch, codes=codes, steps=3, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a["codes"], codes) and torch.equal(a["pointmap"], b["pointmap"])


def test_perfect_decoder_gives_the_true_future_in_metres():
    m = build(("pointmap",)).eval()
    batch = window_batch(2)
    wb = m.window_batch(batch)
    m.vaes["pointmap"].decode_frames = lambda z: wb.pointmap[:, :, W:]  # an oracle decoder
    out = m.predict_future(batch, steps=2)
    v = wb.valid[:, :, W:, 0]
    torch.testing.assert_close(out["pointmap"][v], wb.metres[:, :, W:][v], atol=1e-5, rtol=1e-5)


def with_rays(batch: dict, origin=(0.1, -0.2, -1.0)) -> dict:
    """`batch` with what FrameWindowDataset(rays=True) adds: unit rays to its points from one camera
    centre, the centre, and the points' ranges (0 and a made-up ray where invalid)."""
    o = torch.tensor(origin)
    for part in ("past", "future"):
        metres = PointmapNormalizer(LO, HI).denormalize(batch[f"pointmap_{part}"].movedim(-3, -1))
        valid = batch[f"valid_{part}"][:, :, 0]
        d = metres - o
        r = d.norm(dim=-1)
        rays = torch.where(valid[..., None], d / r[..., None], torch.tensor([0.0, 0.0, 1.0]))
        batch[f"rays_{part}"] = rays.movedim(-1, -3)
        batch[f"origin_{part}"] = o.expand(*valid.shape[:2], 3)[..., None, None].clone()
        batch[f"range_{part}"] = torch.where(valid, r, torch.zeros_like(r))[:, :, None]
    return batch


def test_range_input_through_a_perfect_decoder_gives_the_true_future_in_metres():
    cfg = dataclasses.replace(tiny_cfg(("pointmap",)), pointmap_input="range", range_lo=0.2, range_hi=2.5)
    torch.manual_seed(0)
    m = LatentModel.from_config(cfg).eval()
    batch = with_rays(window_batch(2))
    wb = m.window_batch(batch)
    x = m.pointmap_input(wb)
    assert torch.equal(x[:, :, :, 0], x[:, :, :, 2])  # one range on every channel
    m.vaes["pointmap"].decode_frames = lambda z: x[:, :, W:]  # an oracle decoder of the true future's ranges
    out = m.predict_future(batch, steps=2)
    v = wb.valid[:, :, W:, 0]
    torch.testing.assert_close(out["pointmap"][v], wb.metres[:, :, W:][v], atol=1e-5, rtol=1e-5)
    with pytest.raises(InputError, match="ray"):
        m.predict_future(window_batch(2), steps=2)  # a batch without rays names what is missing


def test_residual_decode_adds_the_decoded_change_to_the_observed_frame():
    m = build().eval()
    m.cfg.diffusion = dataclasses.replace(m.cfg.diffusion, decode="residual")
    batch = window_batch(2)
    wb = m.window_batch(batch)
    for vae in m.vaes.values():  # a decoder whose output is the latent's first channels, upsampled
        vae.decode_frames = lambda z: torch.nn.functional.interpolate(
            z[..., :3, :, :].flatten(0, -4), size=(S, S)
        ).reshape(*z.shape[:-3], 3, S, S)
    out = m.predict_future(batch, steps=2)
    decode = m.vaes["pointmap"].decode_frames
    change = decode(out["pointmap/latents"]) - decode(m.latents(wb, "pointmap")[:, :, W - 1 : W])
    want = input_to_pointmap(wb.pointmap[:, :, W - 1 : W] + change, m.normalizer)
    seen = wb.valid[:, :, W - 1 : W, 0].expand(-1, -1, W, -1, -1)
    torch.testing.assert_close(out["pointmap"][seen], want[seen], atol=1e-5, rtol=1e-5)
    plain = input_to_pointmap(decode(out["pointmap/latents"]), m.normalizer)
    torch.testing.assert_close(out["pointmap"][~seen], plain[~seen])  # unseen by the last frame: plain decode
    assert float(out["rgb"].min()) >= 0.0 and float(out["rgb"].max()) <= 1.0
    m.cfg.diffusion = dataclasses.replace(m.cfg.diffusion, decode="sideways")
    with pytest.raises(ConfigError, match="decode"):
        check_latent_config(m.cfg)


def test_composite_decode_keeps_the_observed_frame_where_the_decode_predicts_no_motion():
    m = build().eval()
    m.cfg.diffusion = dataclasses.replace(m.cfg.diffusion, decode="composite")
    batch = window_batch(2)
    wb = m.window_batch(batch)
    # box 1 m wide in x and y: a normalised 0.04 in x is 2 cm, 0.01 is 5 mm; 0.3 of RGB's [-1, 1] is 0.15 of 1
    ramp = torch.zeros(S, S)
    ramp[:, : S // 2] = 1.0  # the left half moves (above the thresholds), the right half barely
    for name, big, small in (("pointmap", 0.04, 0.01), ("rgb", 0.3, 0.1)):
        step = torch.zeros(3, S, S)
        step[0] = big * ramp + small * (1 - ramp)
        m.vaes[name].decode_frames = lambda z, step=step: (
            torch.full((*z.shape[:-3], 3, S, S), 0.1) + (step if z.shape[2] == W else 0.0)
        )
    out = m.predict_future(batch, steps=2)
    left = torch.zeros(S, S, dtype=torch.bool)
    left[:, : S // 2] = True
    t = W - 1
    seen = wb.valid[:, :, t : t + 1, 0].expand(-1, -1, W, -1, -1)
    plain = input_to_pointmap(torch.full((3, S, S), 0.1) + torch.stack([0.04 * ramp, 0 * ramp, 0 * ramp]), m.normalizer)
    observed = wb.metres[:, :, t : t + 1].expand(-1, -1, W, -1, -1, -1)
    moving = left.expand_as(seen)
    torch.testing.assert_close(out["pointmap"][moving], plain.expand_as(out["pointmap"])[moving])
    torch.testing.assert_close(out["pointmap"][~moving & seen], observed[~moving & seen])
    # pixels the last frame does not see take the plain decode whatever it predicts
    torch.testing.assert_close(
        out["pointmap"][~seen & ~moving][..., 0],
        torch.full_like(out["pointmap"][~seen & ~moving][..., 0], (0.11 + 1) * 0.5 - 0.5),
    )
    rgb_last = ((wb.rgb[:, :, t] + 1) * 0.5).movedim(-3, -1).unsqueeze(2).expand_as(out["rgb"])
    assert torch.allclose(out["rgb"][:, :, :, :, S // 2 :], rgb_last[:, :, :, :, S // 2 :])
    assert torch.allclose(out["rgb"][:, :, :, :, : S // 2, 0], torch.tensor((0.1 + 0.3 + 1) * 0.5))


def test_copy_last_baseline_known_answer():
    m = build(("pointmap",)).eval()
    batch = window_batch(3, shift=0.01)  # the scene moves 1 cm in x per frame
    res = m.evaluate_future(batch, steps=2, chamfer_points=64)
    # future frames are 1 and 2 frames past the last one: |dx| = 10, 20 mm; L1 averages x, y, z
    assert res["copy_last_pm_l1_mm"] == pytest.approx(5.0, abs=0.05)
    for key in ("pm_l1_mm", "chamfer_mm", "copy_last_chamfer_mm", "copy_last_vae_pm_l1_mm"):
        assert np.isfinite(res[key])
    assert "rgb_psnr" not in res


def test_moving_pixel_figures_known_answer():
    m = build(("pointmap",)).eval()
    batch = window_batch(3, shift=0.02)  # every valid pixel moves 2 cm in x per frame
    res = m.evaluate_future(batch, steps=2, chamfer_points=64)
    # both future frames move (20 and 40 mm > 10 mm): all pixels are moving pixels, none static
    assert res["moving_fraction"] == 1.0 and res["moving_threshold_m"] == 0.01
    assert res["copy_last_pm_l1_moving_mm"] == pytest.approx(10.0, abs=0.05)
    assert res["copy_last_pm_l1_moving_mm"] == pytest.approx(res["copy_last_pm_l1_mm"], abs=1e-4)
    assert np.isnan(res["copy_last_pm_l1_static_mm"]) and np.isnan(res["pm_l1_static_mm"])
    for tag in ("", "copy_last_", "copy_last_vae_"):
        for key in ("pm_l1_moving_mm", "pm_median_moving_mm", "chamfer_moving_mm"):
            assert np.isfinite(res[tag + key]), tag + key
    # above 3 cm only the second future frame moves: 40 mm moving, 20 mm static
    res = m.evaluate_future(batch, steps=2, chamfer_points=64, moving_threshold_m=0.03)
    assert res["moving_fraction"] == 0.5 and res["moving_threshold_m"] == 0.03
    assert res["copy_last_pm_l1_moving_mm"] == pytest.approx(40 / 3, abs=0.05)
    assert res["copy_last_pm_l1_static_mm"] == pytest.approx(20 / 3, abs=0.05)
    assert res["copy_last_pm_median_moving_mm"] == pytest.approx(40.0, abs=0.1)


def test_latent_change_ratio_known_answers():
    """0 for a copy of the last latent, 1 for the true future, 0.5 for half the way; NaN when nothing moves."""
    from geomola.models.latent_model import latent_change_ratio

    last = torch.randn(2, 1, 1, 4, 3, 3)
    future = last + torch.randn(2, 1, 2, 4, 3, 3)
    observed = torch.cat([last, future], dim=2)
    assert latent_change_ratio(last.expand_as(future), observed) == pytest.approx(0.0)
    assert latent_change_ratio(future, observed) == pytest.approx(1.0)
    assert latent_change_ratio(last + 0.5 * (future - last), observed) == pytest.approx(0.5)
    assert np.isnan(latent_change_ratio(future, torch.cat([last, last.expand_as(future)], dim=2)))
    res = build(("pointmap",)).eval().evaluate_future(window_batch(3, shift=0.01), steps=2, chamfer_points=64)
    assert np.isfinite(res["latent_change_ratio"]) and res["latent_change_ratio"] > 0  # noise sampled, not a copy


def test_cached_latents_give_the_same_loss():
    m = build()
    batch = window_batch()
    wb = m.window_batch(batch)
    cached = dict(batch)
    for name in ("pointmap", "rgb"):
        lat = m.latents(wb, name).transpose(1, 2)[:, :, 0]  # (B, 2w, C, h, w), no camera axis
        cached[f"latent_{name}_past"], cached[f"latent_{name}_future"] = lat[:, :W], lat[:, W:]
    torch.manual_seed(7)
    a, _ = m.loss(batch)
    torch.manual_seed(7)
    b, _ = m.loss(cached)
    assert a.item() == pytest.approx(b.item(), rel=1e-6)


def test_stored_sentence_embeddings_and_camera_axis():
    m = build(text="stored")
    batch = window_batch()
    two_views = {
        k: (v.unsqueeze(2) if k.split("_")[0] in ("rgb", "pointmap", "valid") else v) for k, v in batch.items()
    }  # (B, w, V=1, C, H, W), as with a camera list
    torch.manual_seed(3)
    a, metrics = m.loss(batch)
    torch.manual_seed(3)
    b, _ = m.loss(two_views)
    assert a.item() == pytest.approx(b.item(), rel=1e-6)
    no_lang = dict(batch, lang_embedding=torch.zeros(B, 0))
    with pytest.raises(InputError, match="lang_embedding"):
        m.loss(no_lang)


def test_bad_batches_are_clear_errors():
    m = build()
    batch = window_batch()
    with pytest.raises(InputError, match="rgb_future"):
        m.loss({k: v for k, v in batch.items() if k != "rgb_future"})
    with pytest.raises(InputError, match="expects"):
        m.loss(dict(batch, rgb_past=torch.zeros(B, W, 3, 8, 8), rgb_future=torch.zeros(B, W, 3, 8, 8)))


def test_config_round_trip_and_presets():
    cfg = tiny_cfg()
    again = config_from_dict(LatentModelConfig, config_to_dict(cfg))
    assert again == cfg
    with pytest.raises(ConfigError, match="unknown"):
        config_from_dict(LatentModelConfig, {**config_to_dict(cfg), "colour": 1})
    for name in ("tiny", "rlbench", "calvin", "aloha"):
        p = get_preset(name)
        assert p.codebook.num_codes == 64 and p.codebook.code_dim == 32
        assert p.encoder.n_queries == 4
    assert get_preset("rlbench").image_size == (256, 256)
    assert get_preset("calvin").image_size == (192, 192)  # 200 is no multiple of patch 16 (issue 12)
    assert get_preset("rlbench").encoder.patch_size == 16
    assert get_preset("rlbench").encoder.hidden == 768
    tiny = get_preset("tiny")
    assert tiny.encoder.dropout == 0 and tiny.diffusion.dropout == 0
    with pytest.raises(ConfigError):
        get_preset("huge")


@pytest.mark.parametrize("name", ["tiny", "rlbench", "calvin", "aloha"])
def test_preset_noise_schedules_reach_pure_noise(name):
    from geomola.models.future_diffusion import latent_scheduler

    cfg = get_preset(name).diffusion
    sched = latent_scheduler(cfg)
    assert sched.config.clip_sample is False and sched.config.prediction_type == cfg.prediction
    assert cfg.prediction == ("sample" if name == "tiny" else "epsilon")  # the paper's, beyond tiny
    assert sched.alphas_cumprod[-1].item() < 0.01  # sampling starts from N(0, I): x_T must be noise


def test_state_dict_round_trip_rebuilds_the_model():
    m = build(seed=5).eval()
    clone = LatentModel.from_config(config_from_dict(LatentModelConfig, config_to_dict(m.cfg)))
    clone.load_state_dict(m.state_dict())
    clone.eval()
    batch = window_batch()
    assert torch.equal(m.encode_codes(batch), clone.encode_codes(batch))


def test_residual_target_round_trip_and_scale():
    from geomola.models.future_diffusion import FutureBranch

    cfg = DiffusionConfig(hidden=16, depth=1, heads=2, latent_patch=2, train_timesteps=10, residual=True)
    br = FutureBranch(cfg, latent_channels=2, latent_size=(4, 4), window=2, n_views=1, code_dim=4, n_codes=2)
    past, future = torch.randn(3, 1, 2, 2, 4, 4), torch.randn(3, 1, 2, 2, 4, 4) * 0.1
    future = future + past[:, :, -1:]
    assert br.target_scale.item() == 0.0
    x0 = br.to_target(past, future)  # training mode: measures the scale on this batch
    assert x0.std().item() == pytest.approx(1.0, rel=1e-4)
    torch.testing.assert_close(br.from_target(past, x0), future)
    # the zero change decodes to copying the last past frame
    torch.testing.assert_close(br.from_target(past, torch.zeros_like(x0)), past[:, :, -1:].expand_as(future))
    absolute = FutureBranch(dataclasses.replace(cfg, residual=False), 2, (4, 4), 2, 1, 4, 2)
    assert torch.equal(absolute.to_target(past, future), future)


def test_ddim_sampler_option():
    cfg = tiny_cfg(("pointmap",))
    cfg.diffusion.sampler = "ddim"
    torch.manual_seed(0)
    m = LatentModel.from_config(cfg).eval()
    batch = window_batch()
    a = m.predict_future(batch, steps=3, generator=torch.Generator().manual_seed(2))
    b = m.predict_future(batch, steps=3, generator=torch.Generator().manual_seed(2))
    assert a["pointmap"].shape == (B, 1, W, S, S, 3) and torch.equal(a["pointmap"], b["pointmap"])
    cfg.diffusion.sampler = "euler"
    with pytest.raises(ValueError, match="sampler"):
        LatentModel.from_config(cfg).predict_future(batch, steps=2)


def _branch(**changes):
    """A small FutureBranch (2 latent channels, 4x4 latents, window 2) of a DiffusionConfig."""
    from geomola.models.future_diffusion import FutureBranch

    cfg = DiffusionConfig(hidden=16, depth=1, heads=2, latent_patch=2, train_timesteps=20, **changes)
    return FutureBranch(cfg, latent_channels=2, latent_size=(4, 4), window=2, n_views=1, code_dim=4, n_codes=2)


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_untrained_denoiser_loss_is_the_mean_square_of_its_target(prediction):
    """Zero-initialised outputs predict 0: the first loss is E[eps^2] (epsilon) or E[x0^2] (sample)."""
    br = _branch(prediction=prediction)
    past, future = torch.randn(4, 1, 2, 2, 4, 4), 3.0 * torch.randn(4, 1, 2, 2, 4, 4)
    codes = torch.randn(4, 2, 4)
    torch.manual_seed(5)
    loss = br.loss(past, future, codes)
    torch.manual_seed(5)
    torch.randint(0, 20, (4,))  # the same draws as the loss: steps, then the noise
    eps = torch.randn_like(future)
    expected = (future**2).mean() if prediction == "sample" else (eps**2).mean()
    torch.testing.assert_close(loss, expected)


def test_untrained_residual_sample_predictor_says_nothing_moves():
    """x0 = 0 from every DDIM step: the sampled future is exactly the last past frame."""
    br = _branch(prediction="sample", residual=True, sampler="ddim").eval()
    br.target_scale.fill_(2.0)
    past = torch.randn(3, 1, 2, 2, 4, 4)
    out = br.sample(past, torch.randn(3, 2, 4), steps=2, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(out, past[:, :, -1:].expand_as(out))


def test_sampling_starts_from_pure_noise_for_any_step_count():
    from geomola.models.future_diffusion import make_sampler

    br = _branch(sampler="ddim")
    for steps, first in ((1, 19), (2, 19), (4, 19)):
        sched = make_sampler(br.cfg, br.scheduler)
        sched.set_timesteps(steps)
        assert int(sched.timesteps[0]) == first and len(sched.timesteps) == steps


def test_timestep_power_leans_training_noise_towards_pure_noise():
    torch.manual_seed(0)
    uniform = _branch().draw_timesteps(40_000, torch.device("cpu")).float()
    leaning = _branch(timestep_power=3.0).draw_timesteps(40_000, torch.device("cpu")).float()
    assert uniform.min() == 0 and uniform.max() == 19 and leaning.min() >= 0 and leaning.max() == 19
    assert uniform.mean().item() == pytest.approx(9.5, abs=0.1)  # (T - 1) / 2
    assert leaning.mean().item() == pytest.approx(20 * 3 / 4 - 0.5, abs=0.1)  # E[floor(T u^(1/3))]
    with pytest.raises(ValueError, match="timestep_power"):
        _branch(timestep_power=0.0)
    with pytest.raises(ValueError, match="prediction"):
        _branch(prediction="v_prediction")


def test_past_dropout_hides_the_past_from_that_share_of_training_samples():
    """p=1: every sample's past is zeroed, so the training loss cannot depend on the past; p=0 and
    evaluation mode pass the past unchanged; the share dropped follows p."""
    torch.manual_seed(
        3
    )  # inputs fixed: drawn from whatever state earlier tests left, two pasts once gave losses 1e-4 apart
    past_a, past_b = torch.randn(64, 1, 2, 2, 4, 4), torch.randn(64, 1, 2, 2, 4, 4)
    future, codes = torch.randn(64, 1, 2, 2, 4, 4), torch.randn(64, 2, 4)
    torch.manual_seed(0)
    hidden = _branch(past_dropout=1.0)
    for p in hidden.parameters():  # outputs that depend on their inputs (zero-initialised otherwise)
        torch.nn.init.normal_(p, std=0.3)
    losses = []
    for past in (past_a, past_b):
        torch.manual_seed(1)
        losses.append(float(hidden.loss(past, future, codes)))
    assert losses[0] == pytest.approx(losses[1], rel=1e-6)
    seen = _branch(past_dropout=0.0)
    seen.load_state_dict(hidden.state_dict())
    both = []
    for past in (past_a, past_b):
        torch.manual_seed(1)
        both.append(float(seen.loss(past, future, codes)))
    assert both[0] != pytest.approx(both[1], rel=1e-3)
    torch.testing.assert_close(hidden.eval().seen_past(past_a), past_a)
    half = _branch(past_dropout=0.5)
    torch.manual_seed(2)
    zeroed = (half.seen_past(torch.ones(4000, 1, 2, 2, 4, 4)).flatten(1).sum(1) == 0).float().mean()
    assert float(zeroed) == pytest.approx(0.5, abs=0.03)
    with pytest.raises(ValueError, match="past_dropout"):
        _branch(past_dropout=1.5)


def test_hide_current_keeps_the_current_frame_from_the_denoiser_in_training_and_sampling():
    """With hide_current the denoiser's inputs lack the last past frame: changing it alters neither the
    loss (absolute targets) nor a seeded sample; changing the frame before it does."""
    torch.manual_seed(0)
    hidden = _branch(hide_current=True, inference_steps=2)
    for p in hidden.parameters():  # outputs that depend on their inputs (zero-initialised otherwise)
        torch.nn.init.normal_(p, std=0.3)
    past, future, codes = torch.randn(8, 1, 2, 2, 4, 4), torch.randn(8, 1, 2, 2, 4, 4), torch.randn(8, 2, 4)
    other_current = past.clone()
    other_current[:, :, -1] = torch.randn_like(past[:, :, -1])
    other_before = past.clone()
    other_before[:, :, 0] = torch.randn_like(past[:, :, 0])

    def loss_and_sample(p: torch.Tensor) -> tuple[float, torch.Tensor]:
        torch.manual_seed(1)
        loss = float(hidden.train().loss(p, future, codes))
        return loss, hidden.eval().sample(p, codes, generator=torch.Generator().manual_seed(2))

    loss, sample = loss_and_sample(past)
    loss_current, sample_current = loss_and_sample(other_current)
    loss_before, sample_before = loss_and_sample(other_before)
    assert loss_current == pytest.approx(loss, rel=1e-6)
    torch.testing.assert_close(sample_current, sample)
    assert loss_before != pytest.approx(loss, rel=1e-3)
    assert not torch.allclose(sample_before, sample)
