"""A pinhole camera recovered from a world-frame pointmap (formats that store point clouds but no camera).

Each valid pixel (u, v) = (column, row) of a pointmap is the projection of its world point, so the
3x4 projection matrix follows from a direct linear transform over those pairs (with Hartley's
normalisation), and K and the pose from its RQ decomposition. Exact for pointmaps that were
back-projected from depth; needs points that are not all on one plane.
"""

from __future__ import annotations

import numpy as np

MAX_FIT_POINTS = 4000  # an evenly strided subset is plenty for 11 unknowns


def _normaliser(x: np.ndarray) -> np.ndarray:
    """Similarity moving points (N, d) to the origin with mean distance sqrt(d)."""
    d = x.shape[1]
    c = x.mean(0)
    s = np.sqrt(d) / max(np.mean(np.linalg.norm(x - c, axis=1)), 1e-12)
    T = np.eye(d + 1)
    T[:d, :d] *= s
    T[:d, d] = -s * c
    return T


def fit_pinhole(pointmap: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(K 3x3 OpenCV, camera-to-world 4x4, RMS reprojection error in pixels) of a (H, W, 3) pointmap.

    Raises ValueError when fewer than 12 valid points or a degenerate (planar) set is given.
    """
    pm = np.asarray(pointmap, np.float64)
    h, w = pm.shape[:2]
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    ok = np.isfinite(pm).all(-1)
    X, uv = pm[ok], np.stack([u[ok], v[ok]], -1)
    if len(X) < 12:
        raise ValueError(f"only {len(X)} valid points")
    step = max(1, len(X) // MAX_FIT_POINTS)
    X, uv = X[::step], uv[::step]
    Tx, Tu = _normaliser(X), _normaliser(uv)
    Xn = np.c_[X, np.ones(len(X))] @ Tx.T
    un = (np.c_[uv, np.ones(len(uv))] @ Tu.T)[:, :2]
    zeros = np.zeros_like(Xn)
    A = np.concatenate(
        [
            np.c_[Xn, zeros, -un[:, :1] * Xn],
            np.c_[zeros, Xn, -un[:, 1:2] * Xn],
        ]
    )
    _, sv, vt = np.linalg.svd(A, full_matrices=False)
    if sv[-2] < 1e-9 * sv[0]:
        raise ValueError("the points are degenerate (all on one plane or line)")
    P = np.linalg.inv(Tu) @ vt[-1].reshape(3, 4) @ Tx
    K, R, t = _decompose(P)
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ t
    proj = (X - c2w[:3, 3]) @ c2w[:3, :3] @ K.T
    rms = float(np.sqrt(np.mean(np.sum((proj[:, :2] / proj[:, 2:3] - uv) ** 2, axis=1))))
    return K, c2w, rms


def _decompose(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K (positive diagonal, K[2, 2] = 1), rotation R (det +1) and t with P ~ K [R | t]."""
    M = P[:, :3]
    if np.linalg.det(M) < 0:  # the overall sign of P is free: choose the one with det(R) = +1
        P, M = -P, -M
    # RQ decomposition through QR of the row-reversed transpose
    flip = np.eye(3)[::-1]
    q, r = np.linalg.qr((flip @ M).T)
    K = flip @ r.T @ flip
    R = flip @ q.T
    signs = np.diag(np.sign(np.diag(K)))
    K, R = K @ signs, signs @ R
    t = np.linalg.solve(K, P[:, 3])
    scale = K[2, 2]
    return K / scale, R, t
