"""Workspace bounds: crop masks and the [-1, 1] normalisation, for numpy arrays and torch tensors."""

from __future__ import annotations

from typing import Any

import numpy as np

from geomola.geometry._backend import as_float, check_tail, is_torch, like

Array = Any  # numpy array or torch tensor


def _bounds(x: Array, lo: Any, hi: Any) -> tuple[Array, Array]:
    """lo and hi in x's array kind, checked to be (3,)-like with lo < hi where given as data."""
    if not is_torch(lo) and not is_torch(hi):
        lo_np, hi_np = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        if lo_np.shape != hi_np.shape:
            raise ValueError(f"bounds: lo {lo_np.shape} and hi {hi_np.shape} differ in shape")
        if np.any(hi_np <= lo_np):
            raise ValueError(f"bounds: need lo < hi on every axis, got lo={lo_np}, hi={hi_np}")
    return like(lo, x), like(hi, x)


def crop_points_to_bounds(points: Array, lo: Any, hi: Any) -> Array:
    """Boolean mask (...) of points (..., 3) inside the closed box [lo, hi]; NaN points are outside."""
    points = as_float(points)
    check_tail(points, (3,), "points")
    lo, hi = _bounds(points, lo, hi)
    inside = (points >= lo) & (points <= hi)
    return inside[..., 0] & inside[..., 1] & inside[..., 2]


def normalise_to_bounds(x: Array, lo: Any, hi: Any) -> Array:
    """Map x from [lo, hi] to [-1, 1] per axis (values outside the box map outside [-1, 1])."""
    x = as_float(x)
    lo, hi = _bounds(x, lo, hi)
    return (x - lo) / (hi - lo) * 2 - 1


def denormalise_from_bounds(x: Array, lo: Any, hi: Any) -> Array:
    """Inverse of normalise_to_bounds: map x from [-1, 1] back to [lo, hi]."""
    x = as_float(x)
    lo, hi = _bounds(x, lo, hi)
    return (x + 1) / 2 * (hi - lo) + lo
