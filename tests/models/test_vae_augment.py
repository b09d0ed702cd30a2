"""Augmentation of the VAEs' training frames: known answers for the flip, the value similarity and the border."""

from __future__ import annotations

import torch

from geomola.models.vae_augment import AugmentRanges, augment_frames

IDENTITY = dict(zoom=(1.0, 1.0), shift=0.0, flip=0.0, value_scale=(1.0, 1.0), value_yaw_deg=0.0, value_shift=0.0)


def _pointmaps() -> tuple[torch.Tensor, torch.Tensor]:
    """Two 6x8 pointmaps with an invalid column (zeros there, as the VAEs get them)."""
    x = torch.randn(2, 3, 6, 8)
    valid = torch.ones(2, 1, 6, 8, dtype=torch.bool)
    valid[:, :, :, 2] = False
    return torch.where(valid, x, torch.zeros_like(x)), valid


def test_identity_ranges_return_the_frames_unchanged():
    x, valid = _pointmaps()
    out, out_valid = augment_frames(x, valid, AugmentRanges(**IDENTITY))
    torch.testing.assert_close(out, x)
    assert torch.equal(out_valid, valid)
    rgb, none = augment_frames(x, None, AugmentRanges(**IDENTITY))
    torch.testing.assert_close(rgb, x)
    assert none is None


def test_a_certain_flip_mirrors_pixels_and_mask_and_scales_values():
    """flip = 1 mirrors every frame left-right; value_scale (2, 2) doubles every valid point, invalid stay 0."""
    x, valid = _pointmaps()
    ranges = AugmentRanges(**{**IDENTITY, "flip": 1.0, "value_scale": (2.0, 2.0)})
    out, out_valid = augment_frames(x, valid, ranges)
    torch.testing.assert_close(out, 2.0 * x.flip(-1))
    assert torch.equal(out_valid, valid.flip(-1))


def test_zooming_out_leaves_an_invalid_border_around_the_shrunk_frame():
    """zoom 0.5 shrinks an 8x8 pointmap into its centre 4x4: the 2-pixel border lies outside the input,
    so it is invalid and 0; the centre keeps valid points taken from the input."""
    x = torch.randn(1, 3, 8, 8)
    valid = torch.ones(1, 1, 8, 8, dtype=torch.bool)
    out, out_valid = augment_frames(x, valid, AugmentRanges(**{**IDENTITY, "zoom": (0.5, 0.5)}))
    border = torch.ones(8, 8, dtype=torch.bool)
    border[2:6, 2:6] = False
    assert not out_valid[0, 0][border].any()
    assert (out[0][:, border] == 0).all()
    assert out_valid[0, 0][~border].all()
    centre = out[0][:, ~border].T  # each output point is one of the input's points
    inputs = x[0].flatten(1).T
    assert all(bool((inputs == p).all(dim=1).any()) for p in centre)


def test_a_shared_shift_moves_all_three_channels_by_one_draw_per_frame():
    """shared_shift: a range input (one distance on three channels) stays one distance, moved per frame."""
    r = torch.rand(4, 1, 8, 8) * 0.5
    x, valid = r.expand(4, 3, 8, 8).clone(), torch.ones(4, 1, 8, 8, dtype=torch.bool)
    ranges = AugmentRanges(**{**IDENTITY, "value_shift": 0.3, "shared_shift": True})
    out, _ = augment_frames(x, valid, ranges, generator=torch.Generator().manual_seed(0))
    assert torch.equal(out[:, 0], out[:, 1]) and torch.equal(out[:, 0], out[:, 2])
    moved = (out - x)[:, 0].flatten(1)
    assert torch.allclose(moved, moved[:, :1].expand_as(moved), atol=1e-6)  # one shift per frame
    assert moved[:, 0].abs().max() <= 0.3 and len(set(moved[:, 0].tolist())) == 4
    per_axis, _ = augment_frames(x, valid, AugmentRanges(**{**IDENTITY, "value_shift": 0.3}))
    assert not torch.equal(per_axis[:, 0], per_axis[:, 1])  # the default draws one per axis
