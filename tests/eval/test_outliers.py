"""open3d clean-up: statistical outlier removal drops exactly the flying points; voxel means are known."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("open3d", reason="open3d-cpu (the viz extra) is not installed")

from geomola.errors import ConfigError  # noqa: E402
from geomola.eval.outliers import inlier_mask, make_point_filter, remove_outliers, voxel_downsample  # noqa: E402


def _plane_with_flyers() -> tuple[np.ndarray, np.ndarray]:
    """A 30 x 30 grid at 1 cm on z = 0 and 5 points floating 20-40 cm above it (a depth edge's flyers)."""
    g = np.stack(np.meshgrid(np.arange(30) * 0.01, np.arange(30) * 0.01, indexing="ij"), -1).reshape(-1, 2)
    plane = np.concatenate([g, np.zeros((len(g), 1))], 1)
    flyers = np.array([[0.05, 0.05, 0.2], [0.15, 0.1, 0.25], [0.2, 0.2, 0.3], [0.1, 0.25, 0.35], [0.25, 0.05, 0.4]])
    return np.concatenate([plane, flyers]), np.arange(len(plane), len(plane) + 5)


def test_statistical_outlier_removal_drops_the_flying_points():
    xyz, flyer_idx = _plane_with_flyers()
    keep = inlier_mask(xyz, neighbours=8, std_ratio=2.0)
    assert not keep[flyer_idx].any()
    assert keep[: len(xyz) - 5].all()
    rgb = np.arange(len(xyz) * 3).reshape(-1, 3).astype(np.uint8)
    kept, kept_rgb = remove_outliers(xyz, rgb, neighbours=8)
    np.testing.assert_array_equal(kept, xyz[:-5])
    np.testing.assert_array_equal(kept_rgb, rgb[:-5])
    assert inlier_mask(xyz[:5], neighbours=8).all()  # too few points to judge: all kept
    with pytest.raises(ConfigError):
        inlier_mask(xyz, neighbours=0)


def test_voxel_downsample_means_per_voxel():
    xyz = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.11, 0.01, 0.01], [0.13, 0.01, 0.01]])
    rgb = np.array([[0, 0, 0], [200, 100, 50], [10, 10, 10], [30, 30, 30]], np.uint8)
    out, out_rgb = voxel_downsample(xyz, rgb, 0.1)
    order = np.argsort(out[:, 0])
    np.testing.assert_allclose(out[order], [[0.02, 0.02, 0.02], [0.12, 0.01, 0.01]], atol=1e-6)
    np.testing.assert_array_equal(out_rgb[order], [[100, 50, 25], [20, 20, 20]])
    with pytest.raises(ConfigError):
        voxel_downsample(xyz, rgb, 0.0)


def test_point_filter_composes_and_is_none_when_unused():
    assert make_point_filter() is None
    xyz, _ = _plane_with_flyers()
    rgb = np.zeros_like(xyz, dtype=np.uint8)
    out, _ = make_point_filter(voxel=0.1, clean=True, neighbours=8)(xyz, rgb)
    # open3d's voxels start half a voxel below the minimum: x, y in [-5, 5), [5, 15), [15, 25), [25, 35) cm
    assert len(out) == 16 and out[:, 2].max() < 1e-6  # 4 x 4 voxels of the plane, no flyer left
    np.testing.assert_allclose(np.unique(out[:, 0]), [0.02, 0.095, 0.2, 0.275], atol=1e-6)


def test_chamfer_with_and_without_flying_points_known_answer():
    """A 20 x 20 plane at 1 cm; the prediction has one interior pixel flown 3 m up.

    raw: pred -> true 3000 mm / 400, true -> pred 10 mm / 400 (the grid neighbour): (7.5 + 0.025) / 2.
    cleaned: the flyer goes, pred -> true 0, true -> pred still 0.025: 0.0125 mm. A std ratio of 8
    keeps the plane's own edge and corner points (their neighbours are farther than the interior's).
    """
    import torch

    from geomola.eval.future_chamfer import pair_chamfer

    g = torch.stack(torch.meshgrid(torch.arange(20) * 0.01, torch.arange(20) * 0.01, indexing="ij"), -1)
    target = torch.cat([g, torch.zeros(20, 20, 1)], -1).double()
    pred = target.clone()
    pred[7, 11, 2] = 3.0
    valid = torch.ones(20, 20, dtype=torch.bool)
    r = pair_chamfer(pred, valid, target, valid, max_points=4096, neighbours=8, std_ratio=8.0)
    assert r["removed_pred"] == pytest.approx(1 / 400) and r["removed_true"] == 0.0
    assert r["raw"] == pytest.approx(3.7625, abs=0.01)  # torch.cdist (float32, matmul form) is good to ~10 um here
    assert r["clean"] == pytest.approx(0.0125, abs=0.01)
