"""Statistics computed at conversion, against values computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

import geomola
from geomola.data.stats import array_stats, scene_bounds, workspace_bounds


def test_array_stats_known_values():
    x = np.arange(101, dtype=np.float64).reshape(101, 1)
    s = array_stats(x)
    assert s.mean == [50.0] and s.min == [0.0] and s.max == [100.0]
    assert s.q01 == [1.0] and s.q50 == [50.0] and s.q99 == [99.0]  # true quantiles, not bins
    assert s.std[0] == pytest.approx(np.std(np.arange(101)))


def test_bounds():
    pose = np.zeros((3, 2, 7))
    pose[:, 0, :3] = [[0, 1, 2], [3, -1, 0], [1, 1, 1]]
    pose[:, 1, :3] = [[-5, 0, 0], [0, 0, 9], [0, 0, 0]]
    b = workspace_bounds(pose)
    assert b.lo == [-5, -1, 0] and b.hi == [3, 1, 9]
    pts = np.stack([np.linspace(0, 1, 1001)] * 3, 1)
    pts[0] = np.nan
    sb = scene_bounds(pts)
    assert sb.lo[0] == pytest.approx(0.011, abs=1e-3) and sb.hi[0] == pytest.approx(0.99, abs=1e-3)


def test_manifest_statistics_match_the_arrays(synthetic_dataset):
    ds = geomola.open_dataset(synthetic_dataset)
    pose = np.concatenate([ds.episode(i)["ee_pose"] for i in range(len(ds))])
    st = ds.statistics.arrays["ee_pose"]
    np.testing.assert_allclose(st.mean, pose.reshape(len(pose), -1).mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st.q95, np.quantile(pose.reshape(len(pose), -1), 0.95, axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ds.statistics.workspace_bounds.lo, pose[..., :3].reshape(-1, 3).min(0), rtol=1e-6)
