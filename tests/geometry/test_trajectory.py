"""Trajectory resampling (ends exact, cubic positions, slerp rotations, step gripper) and normalisation."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from geomola.geometry.trajectory import PositionNormalizer, cubic_resample, resample_path


def _zrot(angle: float) -> np.ndarray:
    return np.array([0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)])


def _path():
    t = np.arange(6, dtype=np.float64)
    pos = np.stack([t * 0.1, t**2 * 0.01, np.sin(t)], -1)[:, None]  # (6, 1, 3)
    quat = np.stack([_zrot(a) for a in np.linspace(0, math.pi / 2, 6)])[:, None]
    grip = np.array([1, 1, 1, 0, 0, 0], dtype=np.float64)[:, None]
    return pos, quat, grip


@pytest.mark.parametrize("horizon", [2, 5, 20])
def test_both_ends_are_hit_exactly(horizon):
    pos, quat, grip = _path()
    p, q, g = resample_path(pos, quat, grip, horizon)
    assert p.shape == (horizon, 1, 3) and q.shape == (horizon, 1, 4) and g.shape == (horizon, 1)
    np.testing.assert_allclose(p[0], pos[0], atol=1e-12)
    np.testing.assert_allclose(p[-1], pos[-1], atol=1e-12)
    np.testing.assert_allclose(np.abs((q[0] * quat[0]).sum(-1)), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.abs((q[-1] * quat[-1]).sum(-1)), 1.0, atol=1e-9)
    assert g[0, 0] == 1 and g[-1, 0] == 0


def test_knots_are_interpolated_and_a_cubic_is_reproduced_between_them():
    pos, quat, grip = _path()
    p, _, _ = resample_path(pos, quat, grip, 11)  # times 0, 0.5, ..., 5: every other sample a knot
    np.testing.assert_allclose(p[::2], pos, atol=1e-12)
    # a straight line is reproduced exactly by the natural spline (zero second derivatives)
    line = np.linspace(0, 1, 4)[:, None] * np.array([1.0, -2.0, 3.0])
    np.testing.assert_allclose(
        cubic_resample(line, np.array([0.5, 1.25, 2.75])),
        np.array([0.5, 1.25, 2.75])[:, None] / 3 * np.array([1.0, -2.0, 3.0]),
        atol=1e-12,
    )


def test_rotation_midpoints_are_slerp():
    quat = np.stack([_zrot(0.0), _zrot(math.pi / 2)])[:, None]
    pos = np.zeros((2, 1, 3))
    grip = np.ones((2, 1))
    _, q, _ = resample_path(pos, quat, grip, 5)  # t = 0, .25, .5, .75, 1
    for i, frac in enumerate([0.0, 0.25, 0.5, 0.75, 1.0]):
        expected = _zrot(frac * math.pi / 2)  # slerp about a fixed axis = proportional angle
        np.testing.assert_allclose(np.abs(q[i, 0] @ expected), 1.0, atol=1e-9)


def test_gripper_is_a_step_not_a_blend():
    pos, quat, grip = _path()
    _, _, g = resample_path(pos, quat, grip, 21)  # times in quarters of a frame
    assert set(np.unique(g)) <= {0.0, 1.0}
    times = np.linspace(0, 5, 21)
    np.testing.assert_array_equal(g[:, 0], grip[np.floor(times + 1e-9).astype(int), 0])


def test_keypose_horizon_one_is_the_last_frame():
    pos, quat, grip = _path()
    p, q, g = resample_path(pos, quat, grip, 1)
    np.testing.assert_allclose(p[0], pos[-1])
    assert g[0, 0] == grip[-1, 0]


def test_normaliser_maps_widened_bounds_to_unit_cube_and_back():
    stats = SimpleNamespace(workspace_bounds=SimpleNamespace(lo=[0.0, -0.5, 1.0], hi=[1.0, 0.5, 1.0]))
    norm = PositionNormalizer.from_statistics(stats, margin=0.05)
    corners = torch.tensor([[-0.05, -0.55, 0.95], [1.05, 0.55, 1.05]])
    torch.testing.assert_close(norm.normalize(corners), torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    x = torch.randn(4, 2, 3)
    torch.testing.assert_close(norm.unnormalize(norm.normalize(x)), x, atol=1e-6, rtol=1e-6)


def test_normaliser_rejects_bad_bounds():
    with pytest.raises(ValueError, match="below"):
        PositionNormalizer.from_bounds([1, 0, 0], [0, 1, 1])
    with pytest.raises(ValueError, match="3 finite"):
        PositionNormalizer.from_bounds([0, 0], [1, 1])
