"""Farthest point sampling: known picks, a brute-force reference, validity, determinism, batching."""

import itertools

import numpy as np
import pytest
import torch

from geomola.geometry import farthest_point_sampling, fps_ratio


def _reference_fps(points, k, start, valid):
    """Plain-Python FPS, one point at a time (ties to the lowest index)."""
    chosen = [start]
    dist = np.full(len(points), np.inf)
    for _ in range(k - 1):
        dist = np.minimum(dist, ((points - points[chosen[-1]]) ** 2).sum(-1))
        masked = np.where(valid, dist, -1.0)
        chosen.append(int(np.argmax(masked)))
    return chosen


def test_known_picks_on_a_line():
    pts = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [10, 0, 0]]])
    idx = farthest_point_sampling(pts, 5, start=torch.tensor([1]))
    # From x=1: 10 is farthest; then 3 (distance 2); then 0 and 2 tie at 1 -> lower index 0.
    assert idx.tolist() == [[1, 4, 3, 0, 2]]


def test_cube_corners_come_before_interior_points():
    gen = torch.Generator().manual_seed(0)
    corners = torch.tensor(list(itertools.product([0.0, 1.0], repeat=3)))
    interior = 0.5 + 0.05 * torch.randn(40, 3, generator=gen)
    pts = torch.cat([interior, corners])[None]
    idx = farthest_point_sampling(pts, 9, start=torch.tensor([0]))
    assert idx[0, 0] == 0
    assert set(idx[0, 1:].tolist()) == set(range(40, 48))
    # The second pick is the corner farthest from the start.
    assert idx[0, 1] == 40 + int(((corners - interior[0]) ** 2).sum(-1).argmax())


def test_matches_reference_with_invalid_points():
    torch.manual_seed(0)
    B, N, k = 3, 200, 30
    pts = torch.randn(B, N, 3, dtype=torch.float64)
    valid = torch.rand(B, N) > 0.3
    pts[~valid] = float("nan")  # invalid points may hold NaN and must not matter
    idx = farthest_point_sampling(pts, k, valid=valid, seed=7)
    for b in range(B):
        assert valid[b, idx[b]].all()
        ref = _reference_fps(np.nan_to_num(pts[b].numpy()), k, int(idx[b, 0]), valid[b].numpy())
        assert idx[b].tolist() == ref


def test_fewer_valid_than_k_repeats_valid_ones():
    pts = torch.randn(1, 10, 3)
    valid = torch.zeros(1, 10, dtype=torch.bool)
    valid[0, [2, 5, 7]] = True
    idx = farthest_point_sampling(pts, 6, valid=valid, seed=1)
    assert set(idx[0].tolist()) == {2, 5, 7}
    assert len(set(idx[0, :3].tolist())) == 3  # each valid point once before any repeat
    with pytest.raises(ValueError, match="no valid point"):
        farthest_point_sampling(pts, 2, valid=torch.zeros(1, 10, dtype=torch.bool))


def test_deterministic_seeds_and_generator():
    pts = torch.randn(4, 100, 3)
    a = farthest_point_sampling(pts, 10, seed=3)
    b = farthest_point_sampling(pts, 10, seed=3)
    assert torch.equal(a, b)
    firsts = {tuple(farthest_point_sampling(pts, 1, seed=s)[:, 0].tolist()) for s in range(6)}
    assert len(firsts) > 1  # the first index depends on the seed
    g1, g2 = torch.Generator().manual_seed(11), torch.Generator().manual_seed(11)
    assert torch.equal(farthest_point_sampling(pts, 8, generator=g1), farthest_point_sampling(pts, 8, generator=g2))


def test_batched_equals_per_item():
    torch.manual_seed(1)
    pts = torch.randn(5, 300, 3)
    valid = torch.rand(5, 300) > 0.2
    batched = farthest_point_sampling(pts, 40, valid=valid, seed=5)
    for b in range(5):
        single = farthest_point_sampling(pts[b : b + 1], 40, valid=valid[b : b + 1], start=batched[b : b + 1, 0])
        assert torch.equal(single[0], batched[b])


def test_fps_ratio_and_bad_input():
    pts = torch.randn(2, 50, 3)
    assert fps_ratio(pts, 0.2).shape == (2, 10)
    assert fps_ratio(pts, 0.001).shape == (2, 1)
    assert fps_ratio(pts, 0.33).shape == (2, round(50 * 0.33))
    with pytest.raises(ValueError, match=r"\(B, N, 3\)"):
        farthest_point_sampling(torch.randn(50, 3), 4)
    with pytest.raises(ValueError, match="ratio"):
        fps_ratio(pts, 0.0)
