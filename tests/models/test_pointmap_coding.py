"""The pointmap VAE's input codings (world xyz, range along the ray) against hand-computed values."""

from __future__ import annotations

import math

import pytest
import torch

from geomola.errors import ConfigError, InputError
from geomola.models.pointmap_coding import FrameGeometry, RangeCoding, XYZCoding, pointmap_coding, range_box
from geomola.models.pretrain_presets import (
    LatentModelConfig,
    check_latent_config,
    config_from_dict,
    config_to_dict,
    get_preset,
)

BIG_BOX = ((-10.0, -10.0, -10.0), (10.0, 10.0, 10.0))


def test_range_input_is_the_distance_from_the_centre_scaled_by_the_box():
    coding = RangeCoding(1.0, 5.0, *BIG_BOX)
    origin = torch.tensor([[0.0, 0.0, 0.0]])
    metres = torch.tensor([[[[1.0, 2.0, 2.0], [float("nan")] * 3]]])  # (1, 1, 2, 3): range 3, then invalid
    ranges = torch.tensor([[[3.0, 0.0]]])
    rays = torch.tensor([[[[1 / 3, 2 / 3, 2 / 3], [0.0, 0.0, 1.0]]]])
    x = coding.to_input(metres, ranges)
    assert x.shape == (1, 3, 1, 2)
    assert torch.allclose(x[0, :, 0, 0], torch.full((3,), 2 * (3 - 1) / 4 - 1))  # 0 on every channel
    assert torch.equal(x[0, :, 0, 1], torch.zeros(3))
    back = coding.to_metres(x, rays, origin)
    assert torch.allclose(back[0, 0, 0], metres[0, 0, 0], atol=1e-6)
    assert torch.allclose(back[0, 0, 1], torch.tensor([0.0, 0.0, 3.0]))  # input 0 -> range 3, the box middle


def test_range_output_is_the_channels_mean_along_the_ray_clipped_to_the_scene_box():
    x = torch.tensor([0.0, 0.5, 1.0]).view(3, 1, 1)  # mean 0.5 -> range 1.5
    ray = torch.tensor([0.0, 0.6, 0.8]).view(1, 1, 3)
    out = RangeCoding(0.0, 2.0, *BIG_BOX).to_metres(x, ray, torch.tensor([1.0, 1.0, 1.0]))
    assert torch.allclose(out[0, 0], torch.tensor([1.0, 1.9, 2.2]))
    clipped = RangeCoding(0.0, 2.0, (0.0, 0.0, 0.0), (2.0, 2.0, 2.0)).to_metres(x, ray, torch.tensor([1.0, 1.0, 1.0]))
    assert torch.allclose(clipped[0, 0], torch.tensor([1.0, 1.9, 2.0]))  # as the windows clip their points


def test_range_coding_refuses_to_run_without_rays():
    coding = RangeCoding(0.0, 1.0, *BIG_BOX)
    frames = FrameGeometry(torch.zeros(1, 1, 3), torch.zeros(1, 1, 3), torch.zeros(3), None)  # no ranges
    with pytest.raises(InputError, match="ray"):
        coding.encode(frames)
    with pytest.raises(InputError, match="ray"):
        coding.decode(torch.zeros(3, 1, 1), FrameGeometry(torch.zeros(1, 1, 3)))
    with pytest.raises(ValueError, match="lo < hi"):
        RangeCoding(2.0, 1.0, *BIG_BOX)


def test_both_codings_share_encode_and_decode_over_the_frames_geometry():
    metres = torch.tensor([[[[1.0, 2.0, 2.0]]]])  # (1, 1, 1, 3)
    frames = FrameGeometry(
        metres, torch.tensor([[[[1 / 3, 2 / 3, 2 / 3]]]]), torch.zeros(1, 3), torch.tensor([[[3.0]]])
    )
    for coding in (RangeCoding(1.0, 5.0, *BIG_BOX), XYZCoding(*BIG_BOX)):
        x = coding.encode(frames)
        assert x.shape == (1, 3, 1, 1)
        assert torch.allclose(coding.decode(x, frames), metres, atol=1e-6)
    flat = FrameGeometry(torch.zeros(2, 4, 5, 6, 3), torch.zeros(2, 4, 5, 6, 3), torch.zeros(2, 4, 3), None).flatten(
        0, 1
    )
    assert flat.metres.shape == (8, 5, 6, 3) and flat.origin.shape == (8, 3) and flat.ranges is None
    with pytest.raises(InputError, match="ray"):  # frames read without rays: the fix is named
        RangeCoding(1.0, 5.0, *BIG_BOX).encode(FrameGeometry(metres))
    assert XYZCoding(*BIG_BOX).encode(FrameGeometry(metres)).shape == (1, 3, 1, 1)  # xyz needs none


def test_xyz_coding_is_the_scene_box_mapping_clipped():
    coding = XYZCoding((0.0, 0.0, 0.0), (2.0, 4.0, 1.0))
    x = coding.to_input(torch.tensor([[[1.0, 1.0, 3.0]]]))
    assert torch.allclose(x[:, 0, 0], torch.tensor([0.0, -0.5, 1.0]))  # z clipped to the box
    assert torch.allclose(coding.to_metres(x)[0, 0], torch.tensor([1.0, 1.0, 1.0]))


def test_range_box_spans_the_nearest_and_farthest_box_points_from_the_centres():
    lo, hi = (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)
    near, far = range_box(torch.tensor([[0.0, 0.0, 5.0]]), lo, hi, margin=0.0)
    assert near == pytest.approx(4.0)
    assert far == pytest.approx(math.sqrt(1 + 1 + 36))
    near, far = range_box(torch.tensor([[0.0, 0.0, 5.0], [0.0, 0.0, 0.5]]), lo, hi, margin=0.1)
    assert near == 0.0  # a centre inside the box; the margin cannot take it below 0
    assert far == pytest.approx(math.sqrt(38) * 1.1)


def test_the_config_names_the_coding_and_old_runs_load_as_xyz():
    assert isinstance(pointmap_coding(get_preset("tiny")), RangeCoding)
    assert isinstance(pointmap_coding(get_preset("rlbench")), XYZCoding)  # the paper's presets keep xyz
    saved = config_to_dict(get_preset("tiny"))
    del saved["pointmap_input"], saved["range_lo"], saved["range_hi"]  # a run from before the option
    assert config_from_dict(LatentModelConfig, saved).pointmap_input == "xyz"
    bad = get_preset("tiny")
    bad.pointmap_input = "depth"
    with pytest.raises(ConfigError, match="pointmap_input"):
        check_latent_config(bad)


def test_the_filled_range_box_holds_every_point_in_the_scene_box_of_the_real_rlbench_sample(rlbench_converted):
    import numpy as np

    import geomola
    from geomola.runs.config import load_config
    from geomola.runs.samples import fill_pretrain_from_dataset

    ds = geomola.open_dataset(rlbench_converted)
    m = fill_pretrain_from_dataset(load_config("pretrain/tiny"), ds).latent_config()
    assert m.pointmap_input == "range" and 0.0 <= m.range_lo < m.range_hi
    lo, hi = np.asarray(m.bounds_lo), np.asarray(m.bounds_hi)
    for e in range(len(ds)):
        ep = ds.episode(e)
        points = ep.pointmap("front", [0, ep.length - 1]).reshape(-1, 3)
        inside = points[np.isfinite(points).all(-1) & (points >= lo).all(-1) & (points <= hi).all(-1)]
        ranges = np.linalg.norm(inside - ep.extrinsics("front", [0])[0, :3, 3], axis=-1)
        assert len(ranges) > 1000
        assert m.range_lo <= ranges.min() and ranges.max() <= m.range_hi
