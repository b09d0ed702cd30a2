"""Policy targets: resampling an end-effector path to a fixed horizon, and position normalisation.

Resampling follows the path frame by frame: a natural cubic spline through the positions, slerp
between neighbouring rotations, and a step (zero-order hold) in the gripper, evaluated at
``horizon`` evenly spaced times from the first to the last frame, so both ends are hit exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from geomola.geometry import quat_slerp_xyzw


def _natural_spline_second_derivatives(y: np.ndarray) -> np.ndarray:
    """Second derivatives at unit-spaced knots of the natural cubic spline through y (T, ...)."""
    n = y.shape[0]
    m = np.zeros_like(y)
    if n < 3:
        return m
    a = np.zeros((n - 2, n - 2))
    idx = np.arange(n - 2)
    a[idx, idx] = 4.0
    a[idx[:-1], idx[:-1] + 1] = 1.0
    a[idx[1:], idx[1:] - 1] = 1.0
    rhs = 6.0 * (y[2:] - 2.0 * y[1:-1] + y[:-2])
    m[1:-1] = np.linalg.solve(a, rhs.reshape(n - 2, -1)).reshape(rhs.shape)
    return m


def cubic_resample(y: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Natural cubic spline through y (T, ...) at knots 0..T-1, evaluated at times (h,)."""
    y = np.asarray(y, dtype=np.float64)
    if y.shape[0] == 1:
        return np.repeat(y, len(times), axis=0)
    m = _natural_spline_second_derivatives(y)
    i = np.clip(np.floor(times).astype(int), 0, y.shape[0] - 2)
    u = (times - i).reshape((-1,) + (1,) * (y.ndim - 1))
    y0, y1, m0, m1 = y[i], y[i + 1], m[i], m[i + 1]
    return (1 - u) * y0 + u * y1 + ((1 - u) ** 3 - (1 - u)) * m0 / 6.0 + (u**3 - u) * m1 / 6.0


def resample_path(
    positions: np.ndarray, quats: np.ndarray, gripper: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample a path (T, A, 3), (T, A, 4) xyzw, (T, A) to `horizon` steps from its first to last frame."""
    positions, quats, gripper = (np.asarray(a, dtype=np.float64) for a in (positions, quats, gripper))
    t_len = positions.shape[0]
    if t_len < 1 or quats.shape[0] != t_len or gripper.shape[0] != t_len:
        raise ValueError(
            f"resample_path: paths must share a non-empty frame axis, got "
            f"{positions.shape}, {quats.shape}, {gripper.shape}"
        )
    if horizon < 1:
        raise ValueError(f"resample_path: horizon must be >= 1, got {horizon}")
    times = np.linspace(0.0, t_len - 1, horizon) if horizon > 1 else np.array([t_len - 1.0])
    pos = cubic_resample(positions, times)
    i = np.clip(np.floor(times).astype(int), 0, max(t_len - 2, 0))
    j = np.minimum(i + 1, t_len - 1)
    u = np.repeat((times - i)[:, None], quats.shape[1], axis=1)
    rot = quat_slerp_xyzw(quats[i], quats[j], u)
    hold = np.minimum(np.floor(times + 1e-9).astype(int), t_len - 1)
    grip = gripper[hold]
    return pos, np.asarray(rot, dtype=np.float64), grip


@dataclass(frozen=True)
class PositionNormalizer:
    """Maps positions in metres to [-1, 1] by workspace bounds widened by a margin, and back."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    @classmethod
    def from_bounds(cls, lo: Any, hi: Any, margin: float = 0.05) -> PositionNormalizer:
        """Normaliser for bounds lo/hi (3 values each) widened by `margin` metres on every side."""
        lo_a, hi_a = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        if lo_a.shape != (3,) or hi_a.shape != (3,) or not np.all(np.isfinite(lo_a + hi_a)):
            raise ValueError(f"PositionNormalizer: bounds must be 3 finite values, got {lo}, {hi}")
        if np.any(hi_a < lo_a):
            raise ValueError(f"PositionNormalizer: upper bound {hi} below lower bound {lo}")
        lo_a, hi_a = lo_a - margin, hi_a + margin
        span = np.maximum(hi_a - lo_a, 1e-3)
        centre = (lo_a + hi_a) / 2
        return cls(tuple((centre - span / 2).tolist()), tuple((centre + span / 2).tolist()))

    @classmethod
    def from_statistics(cls, statistics: Any, margin: float = 0.05) -> PositionNormalizer:
        """Normaliser from a dataset's statistics.workspace_bounds plus a margin (no bounds files)."""
        bounds = statistics.workspace_bounds
        return cls.from_bounds(bounds.lo, bounds.hi, margin)

    def _lo_span(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lo = torch.as_tensor(self.lo, dtype=like.dtype, device=like.device)
        hi = torch.as_tensor(self.hi, dtype=like.dtype, device=like.device)
        return lo, hi - lo

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """Positions (..., 3) in metres to [-1, 1] inside the (widened) workspace."""
        lo, span = self._lo_span(x)
        return (x - lo) / span * 2.0 - 1.0

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised positions (..., 3) back to metres."""
        lo, span = self._lo_span(x)
        return (x + 1.0) / 2.0 * span + lo
