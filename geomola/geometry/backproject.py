"""Depth images to world-frame pointmaps (numpy and torch), and the sources' depth encodings."""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any

import numpy as np
import torch

from geomola.geometry._backend import NP, TORCH, check_tail

Array = Any  # numpy array or torch tensor

_RLBENCH_DEPTH_SCALE = 2**24 - 1


def _inverse_intrinsics(xp: Any, K: Array) -> Array:
    """Closed-form inverse of upper-triangular pinhole intrinsics (works on every torch device)."""
    fx, s, cx = K[..., 0, 0], K[..., 0, 1], K[..., 0, 2]
    fy, cy = K[..., 1, 1], K[..., 1, 2]
    zero, one = xp.zeros_like(fx), xp.ones_like(fx)
    rows = [
        [1 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)],
        [zero, 1 / fy, -cy / fy],
        [zero, zero, one],
    ]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def _backproject(xp: Any, depth: Array, K: Array, c2w: Array, valid: Array | None, grid: Array) -> Array:
    """World points depth * R K^-1 (u, v, 1) + t, NaN where depth is unusable or not valid."""
    ok = xp.isfinite(depth) & (depth > 0)
    if valid is not None:
        ok = ok & valid
    depth = xp.where(ok, depth, xp.zeros_like(depth))  # no inf * 0 below
    ray_to_world = c2w[..., :3, :3] @ _inverse_intrinsics(xp, K)  # (..., 3, 3)
    rays = xp.einsum("...ij,hwj->...hwi", ray_to_world, grid)  # (..., H, W, 3)
    points = depth[..., None] * rays + c2w[..., None, None, :3, 3]
    return xp.where(ok[..., None], points, math.nan)


def _check_inputs(depth: Array, K: Array, c2w: Array, valid: Array | None) -> None:
    """Raise ValueError on shapes that cannot be a depth map and its camera."""
    if depth.ndim < 2:
        raise ValueError(f"depth: expected shape (..., H, W), got {tuple(depth.shape)}")
    check_tail(K, (3, 3), "intrinsics")
    check_tail(c2w, (4, 4), "camera-to-world")
    if valid is not None and tuple(valid.shape[-2:]) != tuple(depth.shape[-2:]):
        raise ValueError(f"valid: shape {tuple(valid.shape)} does not match depth {tuple(depth.shape)}")


def backproject_np(depth: Any, K: Any, c2w: Any, valid: np.ndarray | None = None) -> np.ndarray:
    """Pointmaps (..., H, W, 3) float32 in the world frame from OpenCV-camera depth (..., H, W).

    depth is the z coordinate in the camera frame (metres); pixel (u, v) = (column, row) with
    integer indices. NaN where depth is not finite, <= 0, or valid is False. K and c2w
    broadcast against depth's leading dimensions; the arithmetic runs in float64.
    """
    depth = np.asarray(depth, dtype=np.float64)
    K, c2w = np.asarray(K, dtype=np.float64), np.asarray(c2w, dtype=np.float64)
    valid = None if valid is None else np.asarray(valid, dtype=bool)
    _check_inputs(depth, K, c2w, valid)
    H, W = depth.shape[-2:]
    v, u = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64), indexing="ij")
    grid = np.stack([u, v, np.ones_like(u)], axis=-1)
    return _backproject(NP, depth, K, c2w, valid, grid).astype(np.float32)


def backproject_torch(depth: torch.Tensor, K: Any, c2w: Any, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Torch twin of backproject_np on depth's device, batched over leading dimensions.

    Computes and returns depth's dtype when it is float32 or float64, float32 otherwise
    (half-precision depth is upcast: its rounding would move points by centimetres).
    """
    depth = torch.as_tensor(depth)
    dtype = depth.dtype if depth.dtype in (torch.float32, torch.float64) else torch.float32
    depth = depth.to(dtype)
    K = torch.as_tensor(K).to(device=depth.device, dtype=dtype)
    c2w = torch.as_tensor(c2w).to(device=depth.device, dtype=dtype)
    if valid is not None:
        valid = torch.as_tensor(valid, device=depth.device).bool()
    _check_inputs(depth, K, c2w, valid)
    H, W = depth.shape[-2:]
    v, u = torch.meshgrid(
        torch.arange(H, dtype=dtype, device=depth.device),
        torch.arange(W, dtype=dtype, device=depth.device),
        indexing="ij",
    )
    grid = torch.stack([u, v, torch.ones_like(u)], dim=-1)
    return _backproject(TORCH, depth, K, c2w, valid, grid)


def rlbench_depth_to_metres(depth01: Array, near: Any, far: Any) -> Array:
    """Metric depth near + d (far - near) from RLBench's [0, 1] depth; near/far may be per frame."""
    near = _per_image(near, depth01)
    far = _per_image(far, depth01)
    return near + depth01 * (far - near)


def _per_image(value: Any, depth: Array) -> Any:
    """A scalar unchanged, or per-image values (...,) given two trailing axes to meet (..., H, W)."""
    if isinstance(depth, torch.Tensor):
        value = torch.as_tensor(value, dtype=depth.dtype, device=depth.device)
    else:
        value = np.asarray(value, dtype=np.float64)
    return value if value.ndim == 0 else value[..., None, None]


def decode_rlbench_depth_png(rgb_uint8: np.ndarray) -> np.ndarray:
    """RLBench depth PNG (H, W, 3) uint8 to depth in [0, 1]: (R 65536 + G 256 + B) / (2^24 - 1)."""
    rgb = np.asarray(rgb_uint8)
    if rgb.dtype != np.uint8 or rgb.ndim < 3 or rgb.shape[-1] != 3:
        raise ValueError(f"RLBench depth PNG: expected (H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
    code = rgb.astype(np.uint32)
    value = (code[..., 0] << 16) | (code[..., 1] << 8) | code[..., 2]
    return (value.astype(np.float64) / _RLBENCH_DEPTH_SCALE).astype(np.float32)


def rlbench_depth_bgr_to_metres(bgr: np.ndarray, near: float, far: float) -> np.ndarray:
    """float32 metres from an RLBench depth PNG as OpenCV decodes it (BGR), NaN at the far plane (nothing seen).

    The 24-bit code R 65536 + G 256 + B is exact in float32, so metres = near + code (far - near) / (2^24 - 1)
    is one float32 multiply-add (decode_rlbench_depth_png and rlbench_depth_to_metres in float64 agree
    to float32 rounding, at a third of the passes)."""
    code = (bgr[..., 2].astype(np.uint32) << 16) | (bgr[..., 1].astype(np.uint32) << 8) | bgr[..., 0]
    metres = code.astype(np.float32)
    metres *= np.float32((far - near) / _RLBENCH_DEPTH_SCALE)
    metres += np.float32(near)
    metres[code >= _RLBENCH_DEPTH_SCALE] = np.nan
    return metres


def encode_rlbench_depth_png(d01: Any) -> np.ndarray:
    """Inverse of decode_rlbench_depth_png, rounding as RLBench does: floor(d (2^24-1) + 0.5), clipped."""
    d = np.asarray(d01, dtype=np.float64)
    if not np.all(np.isfinite(d)):
        raise ValueError("RLBench depth: cannot encode non-finite depth values")
    code = np.clip(np.floor(d * _RLBENCH_DEPTH_SCALE + 0.5), 0, _RLBENCH_DEPTH_SCALE).astype(np.uint32)
    return np.stack([(code >> 16) & 255, (code >> 8) & 255, code & 255], axis=-1).astype(np.uint8)


def calvin_deproject_reference(depth: Any, fov_y_deg: float, view_matrix: Any) -> np.ndarray:
    """CALVIN's own deprojection, written as FORMATS.md states it: an independent test reference.

    Pixel (u, v) at depth z goes to the OpenGL camera point ((u - W//2) z/f, -(v - H//2) z/f, -z)
    with f = H / (2 tan(fov/2)), then to the world by inverse(view_matrix). Returns (H, W, 3).
    """
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    f = H / (2.0 * np.tan(np.deg2rad(fov_y_deg) / 2.0))
    rows, cols = np.indices((H, W))
    x = (cols - W // 2) * depth / f
    y = -(rows - H // 2) * depth / f
    cam = np.stack([x, y, -depth, np.ones_like(depth)], axis=0).reshape(4, -1)
    world = np.linalg.inv(np.asarray(view_matrix, dtype=np.float64)) @ cam
    return world[:3].T.reshape(H, W, 3)


class RayCache:
    """World-frame ray directions per (K, c2w, size), reused across frames of a static camera.

    Back-projection then costs one multiply-add per coordinate: points = depth * rays + origin,
    done per coordinate plane (a broadcast over the trailing 3 runs numpy's inner loop 3 elements
    at a time: 2.5x slower). Gives the same points as backproject_np up to float32 rounding. The
    least recently used entry goes when `max_entries` are held (a moving camera fills the cache
    without evicting a static one that is used every frame).
    """

    def __init__(self, max_entries: int = 8):
        self.max_entries = max_entries
        self._cache: OrderedDict[bytes, np.ndarray] = OrderedDict()

    def _planar(self, K: np.ndarray, c2w: np.ndarray, height: int, width: int) -> np.ndarray:
        """(3, H, W) float32 world directions with unit camera-z component, one plane per axis."""
        K64, E64 = np.asarray(K, np.float64), np.asarray(c2w, np.float64)
        key = K64.tobytes() + E64[:3, :3].tobytes() + bytes(f"{height}x{width}", "ascii")
        planar = self._cache.get(key)
        if planar is None:
            v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
            grid = np.stack([u, v, np.ones_like(u)], axis=-1)
            rays = (grid @ (E64[:3, :3] @ _inverse_intrinsics(NP, K64)).T).astype(np.float32)
            planar = np.ascontiguousarray(np.moveaxis(rays, -1, 0))
            if len(self._cache) >= self.max_entries:
                self._cache.popitem(last=False)
            self._cache[key] = planar
        else:
            self._cache.move_to_end(key)
        return planar

    def rays(self, K: np.ndarray, c2w: np.ndarray, height: int, width: int) -> np.ndarray:
        """(H, W, 3) float32 world directions with unit camera-z component."""
        return np.moveaxis(self._planar(K, c2w, height, width), 0, -1)

    def backproject(
        self, depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, valid: np.ndarray | None = None
    ) -> np.ndarray:
        """Pointmap (H, W, 3) float32 of one depth image; NaN where invalid (as backproject_np)."""
        depth = masked_depth(depth, valid)  # NaN depth gives NaN points
        planar = self._planar(K, c2w, *depth.shape)
        origin = np.asarray(c2w, np.float32)[:3, 3]
        points = np.empty((*depth.shape, 3), np.float32)
        for axis in range(3):
            coord = points[..., axis]
            np.multiply(depth, planar[axis], out=coord)
            coord += origin[axis]
        return points


def masked_depth(depth: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """float32 depth with NaN where it is not finite, <= 0 or not `valid`: the pixels that have no point."""
    depth = np.asarray(depth, np.float32)
    ok = np.isfinite(depth) & (depth > 0)
    if valid is not None:
        ok &= valid
    return np.where(ok, depth, np.float32(np.nan))


def camera_matrix(K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """The 3 x 4 float32 [R K^-1 | t] taking (d u, d v, d) to world points: pixel (u, v) at depth d."""
    E = np.asarray(c2w, np.float64)
    ray_to_world = E[:3, :3] @ _inverse_intrinsics(NP, np.asarray(K, np.float64))
    return np.concatenate([ray_to_world, E[:3, 3:4]], axis=1).astype(np.float32)
