"""Workspace bounds: crop masks and [-1, 1] normalisation for numpy and torch."""

import numpy as np
import pytest
import torch

from geomola.geometry import crop_points_to_bounds, denormalise_from_bounds, normalise_to_bounds

LO, HI = np.array([-1.0, 0.0, 0.5]), np.array([1.0, 2.0, 1.5])


def test_crop_mask_known_points_numpy_and_torch():
    pts = np.array(
        [
            [0.0, 1.0, 1.0],  # inside
            [1.0, 2.0, 1.5],  # on the upper corner: inside (closed box)
            [1.01, 1.0, 1.0],  # x too large
            [0.0, -0.1, 1.0],  # y too small
            [0.0, 1.0, np.nan],  # no depth
        ]
    )
    expected = [True, True, False, False, False]
    assert crop_points_to_bounds(pts, LO, HI).tolist() == expected
    mask_t = crop_points_to_bounds(torch.as_tensor(pts, dtype=torch.float32), LO, HI)
    assert mask_t.dtype == torch.bool and mask_t.tolist() == expected
    grid = np.broadcast_to(pts, (2, 3, 5, 3))
    assert crop_points_to_bounds(grid, LO, HI).shape == (2, 3, 5)


def test_normalise_known_values_and_round_trip():
    np.testing.assert_allclose(normalise_to_bounds(LO, LO, HI), [-1, -1, -1])
    np.testing.assert_allclose(normalise_to_bounds(HI, LO, HI), [1, 1, 1])
    np.testing.assert_allclose(normalise_to_bounds([0.5, 0.5, 1.25], LO, HI), [0.5, -0.5, 0.5])
    x = np.random.default_rng(0).uniform(-2, 3, size=(10, 3))
    np.testing.assert_allclose(denormalise_from_bounds(normalise_to_bounds(x, LO, HI), LO, HI), x)
    xt = torch.as_tensor(x)
    out = normalise_to_bounds(xt, torch.as_tensor(LO), torch.as_tensor(HI))
    assert isinstance(out, torch.Tensor)
    np.testing.assert_allclose(out.numpy(), normalise_to_bounds(x, LO, HI))
    np.testing.assert_allclose(denormalise_from_bounds(out, LO, HI).numpy(), x)


def test_bad_bounds_raise():
    with pytest.raises(ValueError, match="lo < hi"):
        normalise_to_bounds(np.zeros(3), HI, LO)
    with pytest.raises(ValueError, match="differ in shape"):
        crop_points_to_bounds(np.zeros((1, 3)), [0, 0], [1, 1, 1])
