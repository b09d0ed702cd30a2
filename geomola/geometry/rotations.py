"""Rotations: quaternions (x, y, z, w), CALVIN/pybullet Euler angles, 6D, axis-angle.

Each formula is written once over a small numpy/torch shim. Names without a suffix accept
either kind and return the same kind; `_np` names always return float64 numpy arrays;
`_torch` names always return tensors. All functions are batched over leading dimensions.

Conventions: quaternions are (x, y, z, w) and Hamilton (R(q1 * q2) = R(q1) R(q2)); canonical
quaternions have w >= 0. Euler angles (a, b, c) follow pybullet's getQuaternionFromEuler,
which CALVIN uses: R = Rz(c) Ry(b) Rx(a). The 6D representation is the first two columns of
the rotation matrix, concatenated [col0, col1].
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from geomola.geometry._backend import (
    as_float,
    as_float64_np,
    as_tensor,
    check_tail,
    like,
    ops,
)

Array = Any  # numpy array or torch tensor

_EPS = 1e-12


# ----------------------------------------------------------------------------- quaternions


def quat_normalize(q: Array) -> Array:
    """Unit quaternion(s) of q; a zero quaternion raises ValueError (numpy input)."""
    q = as_float(q)
    check_tail(q, (4,), "quaternion")
    xp = ops(q)
    n = xp.norm(q, axis=-1, keepdims=True)
    if isinstance(n, np.ndarray) and bool((n <= _EPS).any()):
        raise ValueError("quaternion: cannot normalise a zero-norm quaternion")
    return q / xp.clip(n, _EPS, None)  # tensors: no host sync, a zero stays zero


def quat_canonical(q: Array) -> Array:
    """q with the sign flipped where w < 0 (q and -q are the same rotation)."""
    q = as_float(q)
    xp = ops(q)
    return xp.where(q[..., 3:4] < 0, -q, q)


def quat_wxyz_to_xyzw(q: Array) -> Array:
    """Reorder (w, x, y, z) quaternions (MuJoCo, pytorch3d) to (x, y, z, w)."""
    q = as_float(q)
    check_tail(q, (4,), "quaternion")
    return q[..., [1, 2, 3, 0]]


def quat_xyzw_to_wxyz(q: Array) -> Array:
    """Reorder (x, y, z, w) quaternions to (w, x, y, z)."""
    q = as_float(q)
    check_tail(q, (4,), "quaternion")
    return q[..., [3, 0, 1, 2]]


def quat_conjugate_xyzw(q: Array) -> Array:
    """Conjugate (the inverse of a unit quaternion)."""
    q = as_float(q)
    xp = ops(q)
    return xp.cat([-q[..., :3], q[..., 3:]], axis=-1)


def quat_multiply_xyzw(q1: Array, q2: Array) -> Array:
    """Hamilton product q1 * q2, so that R(q1 * q2) = R(q1) @ R(q2)."""
    q1, q2 = as_float(q1), as_float(q2)
    check_tail(q1, (4,), "q1")
    check_tail(q2, (4,), "q2")
    xp = ops(q1)
    x1, y1, z1, w1 = (q1[..., i] for i in range(4))
    x2, y2, z2, w2 = (q2[..., i] for i in range(4))
    return xp.stack(
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=-1,
    )


def quat_xyzw_to_matrix(q: Array) -> Array:
    """Rotation matrices (..., 3, 3) of (x, y, z, w) quaternions (normalised first)."""
    q = quat_normalize(q)
    xp = ops(q)
    x, y, z, w = (q[..., i] for i in range(4))
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_quat_xyzw(R: Array) -> Array:
    """Canonical (w >= 0) unit quaternions of rotation matrices, robust near 180 degrees.

    Shepperd's method: of the four ways to read the quaternion off R, use the one whose
    pivot (4w^2, 4x^2, 4y^2 or 4z^2) is largest, so no division by a tiny number happens.
    """
    R = as_float(R)
    check_tail(R, (3, 3), "rotation matrix")
    xp = ops(R)
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    pivots = xp.stack(
        [
            1 + r00 - r11 - r22,  # 4 x^2
            1 - r00 + r11 - r22,  # 4 y^2
            1 - r00 - r11 + r22,  # 4 z^2
            1 + r00 + r11 + r22,  # 4 w^2
        ],
        axis=-1,
    )
    # Each candidate is 4 * (pivot component) * q; normalising afterwards removes that factor.
    cand = xp.stack(
        [
            xp.stack([pivots[..., 0], r01 + r10, r02 + r20, r21 - r12], axis=-1),
            xp.stack([r01 + r10, pivots[..., 1], r12 + r21, r02 - r20], axis=-1),
            xp.stack([r02 + r20, r12 + r21, pivots[..., 2], r10 - r01], axis=-1),
            xp.stack([r21 - r12, r02 - r20, r10 - r01, pivots[..., 3]], axis=-1),
        ],
        axis=-2,
    )
    best = xp.argmax(pivots, axis=-1)[..., None, None]
    q = xp.take_along(cand, best, axis=-2)[..., 0, :]
    q = q / xp.norm(q, axis=-1, keepdims=True)
    return quat_canonical(q)


def quat_slerp_xyzw(q0: Array, q1: Array, t: Array | float) -> Array:
    """Spherical linear interpolation along the shorter arc; t = 0 gives q0, t = 1 gives q1 (or -q1)."""
    q0, q1 = quat_normalize(q0), quat_normalize(q1)
    xp = ops(q0)
    t = like(t, q0)[..., None]
    d = xp.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = xp.where(d < 0, -q1, q1)
    d = xp.abs(d)
    sin_theta = xp.sqrt(xp.clip(1 - d * d, 0.0, 1.0))
    theta = xp.arctan2(sin_theta, d)
    near = sin_theta < 1e-6
    safe = xp.where(near, xp.ones_like(sin_theta), sin_theta)
    w0 = xp.where(near, 1 - t, xp.sin((1 - t) * theta) / safe)
    w1 = xp.where(near, t, xp.sin(t * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / xp.norm(out, axis=-1, keepdims=True)


def quat_angle_xyzw(q1: Array, q2: Array) -> Array:
    """Angle in radians (in [0, pi]) of the rotation taking q1 to q2."""
    r = quat_multiply_xyzw(quat_conjugate_xyzw(quat_normalize(q1)), quat_normalize(q2))
    xp = ops(r)
    return 2 * xp.arctan2(xp.norm(r[..., :3], axis=-1), xp.abs(r[..., 3]))


# ----------------------------------------------------------------------------- matrices


def _vee_skew(R: Array) -> Array:
    """(R - R^T) as a vector: 2 sin(angle) * axis."""
    xp = ops(R)
    return xp.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )


def geodesic_angle(R1: Array, R2: Array) -> Array:
    """Angle in radians (in [0, pi]) of R1^T R2, accurate for small and large angles."""
    R1, R2 = as_float(R1), as_float(R2)
    check_tail(R1, (3, 3), "R1")
    check_tail(R2, (3, 3), "R2")
    xp = ops(R1)
    rel = R1.swapaxes(-1, -2) @ R2
    cos2 = rel[..., 0, 0] + rel[..., 1, 1] + rel[..., 2, 2] - 1  # 2 cos(angle)
    sin2 = xp.norm(_vee_skew(rel), axis=-1)  # 2 sin(angle)
    return xp.arctan2(sin2, cos2)


def axis_angle_from_matrix(R: Array) -> tuple[Array, Array]:
    """Unit rotation axis (..., 3) and angle in [0, pi] (...); axis (1, 0, 0) for the identity."""
    q = matrix_to_quat_xyzw(R)
    xp = ops(q)
    s = xp.norm(q[..., :3], axis=-1, keepdims=True)
    angle = 2 * xp.arctan2(s[..., 0], q[..., 3])
    default = xp.zeros_like(q[..., :3])
    default[..., 0] = 1
    tiny = s < 1e-12
    axis = xp.where(tiny, default, q[..., :3] / xp.where(tiny, xp.ones_like(s), s))
    return axis, angle


# ----------------------------------------------------------------------------- Euler (pybullet)


def euler_xyz_to_matrix(e: Array) -> Array:
    """Rotation matrices of pybullet/CALVIN Euler angles (a, b, c): Rz(c) @ Ry(b) @ Rx(a)."""
    e = as_float(e)
    check_tail(e, (3,), "Euler angles")
    xp = ops(e)
    ca, cb, cc = (xp.cos(e[..., i]) for i in range(3))
    sa, sb, sc = (xp.sin(e[..., i]) for i in range(3))
    rows = [
        [cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa],
        [sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa],
        [-sb, cb * sa, cb * ca],
    ]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_to_euler_xyz(R: Array) -> Array:
    """Euler angles (a, b, c) with R = Rz(c) Ry(b) Rx(a); a, c in (-pi, pi], b in [-pi/2, pi/2].

    At gimbal lock (b = +-pi/2) only c - a or c + a is defined: a is set to 0, as pybullet does.
    """
    R = as_float(R)
    check_tail(R, (3, 3), "rotation matrix")
    xp = ops(R)
    cos_b = xp.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)
    lock = cos_b < 1e-9
    b = xp.arctan2(-R[..., 2, 0], cos_b)
    a = xp.where(lock, xp.zeros_like(b), xp.arctan2(R[..., 2, 1], R[..., 2, 2]))
    c = xp.where(
        lock,
        xp.arctan2(-R[..., 0, 1], R[..., 1, 1]),
        xp.arctan2(R[..., 1, 0], R[..., 0, 0]),
    )
    return xp.stack([a, b, c], axis=-1)


def euler_xyz_to_quat_xyzw(e: Array) -> Array:
    """Canonical (w >= 0) quaternions of pybullet Euler angles (pybullet's may differ by sign)."""
    e = as_float(e)
    check_tail(e, (3,), "Euler angles")
    xp = ops(e)
    ca, cb, cc = (xp.cos(e[..., i] / 2) for i in range(3))
    sa, sb, sc = (xp.sin(e[..., i] / 2) for i in range(3))
    q = xp.stack(
        [
            sa * cb * cc - ca * sb * sc,
            ca * sb * cc + sa * cb * sc,
            ca * cb * sc - sa * sb * cc,
            ca * cb * cc + sa * sb * sc,
        ],
        axis=-1,
    )
    return quat_canonical(q)


def quat_xyzw_to_euler_xyz(q: Array) -> Array:
    """Pybullet/CALVIN Euler angles (a, b, c) of (x, y, z, w) quaternions."""
    return matrix_to_euler_xyz(quat_xyzw_to_matrix(q))


def rpy_matrix(roll: Array | float, pitch: Array | float, yaw: Array | float) -> Array:
    """Rz(yaw) @ Ry(pitch) @ Rx(roll), the same convention as euler_xyz_to_matrix."""
    if any(isinstance(v, torch.Tensor) for v in (roll, pitch, yaw)):
        ref = next(v for v in (roll, pitch, yaw) if isinstance(v, torch.Tensor))
        ref = as_float(ref)
        parts = torch.broadcast_tensors(
            *(torch.as_tensor(v, dtype=ref.dtype, device=ref.device) for v in (roll, pitch, yaw))
        )
        return euler_xyz_to_matrix(torch.stack(parts, dim=-1))
    parts = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (roll, pitch, yaw)))
    return euler_xyz_to_matrix(np.stack(parts, axis=-1))


# ----------------------------------------------------------------------------- 6D


def matrix_to_6d(R: Array) -> Array:
    """6D representation (..., 6): the first two columns of R, [col0, col1]."""
    R = as_float(R)
    check_tail(R, (3, 3), "rotation matrix")
    return ops(R).cat([R[..., :, 0], R[..., :, 1]], axis=-1)


def rotation_6d_to_matrix(x: Array) -> Array:
    """Rotation matrices from 6D vectors by Gram-Schmidt on the two columns (any non-degenerate input)."""
    x = as_float(x)
    check_tail(x, (6,), "6D rotation")
    xp = ops(x)
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = a1 / xp.clip(xp.norm(a1, axis=-1, keepdims=True), _EPS, None)
    b2 = a2 - xp.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = b2 / xp.clip(xp.norm(b2, axis=-1, keepdims=True), _EPS, None)
    b3 = xp.cross(b1, b2)
    return xp.stack([b1, b2, b3], axis=-1)


def quat_xyzw_to_6d(q: Array) -> Array:
    """6D representation of (x, y, z, w) quaternions."""
    return matrix_to_6d(quat_xyzw_to_matrix(q))


def rotation_6d_to_quat_xyzw(x: Array) -> Array:
    """Canonical (x, y, z, w) quaternions of 6D vectors."""
    return matrix_to_quat_xyzw(rotation_6d_to_matrix(x))


# ----------------------------------------------------------------------------- fixed-kind entries


def quat_xyzw_to_matrix_np(q: Any) -> np.ndarray:
    """numpy float64 quat_xyzw_to_matrix."""
    return quat_xyzw_to_matrix(as_float64_np(q))


def matrix_to_quat_xyzw_np(R: Any) -> np.ndarray:
    """numpy float64 matrix_to_quat_xyzw."""
    return matrix_to_quat_xyzw(as_float64_np(R))


def geodesic_angle_np(R1: Any, R2: Any) -> np.ndarray:
    """numpy float64 geodesic_angle."""
    return geodesic_angle(as_float64_np(R1), as_float64_np(R2))


def matrix_to_6d_np(R: Any) -> np.ndarray:
    """numpy float64 matrix_to_6d."""
    return matrix_to_6d(as_float64_np(R))


def rotation_6d_to_matrix_np(x: Any) -> np.ndarray:
    """numpy float64 rotation_6d_to_matrix."""
    return rotation_6d_to_matrix(as_float64_np(x))


def quat_xyzw_to_6d_np(q: Any) -> np.ndarray:
    """numpy float64 quat_xyzw_to_6d."""
    return quat_xyzw_to_6d(as_float64_np(q))


def rotation_6d_to_quat_xyzw_np(x: Any) -> np.ndarray:
    """numpy float64 rotation_6d_to_quat_xyzw."""
    return rotation_6d_to_quat_xyzw(as_float64_np(x))


def quat_xyzw_to_matrix_torch(q: Any) -> torch.Tensor:
    """torch quat_xyzw_to_matrix (differentiable; keeps dtype and device)."""
    return quat_xyzw_to_matrix(as_tensor(q))


def matrix_to_quat_xyzw_torch(R: Any) -> torch.Tensor:
    """torch matrix_to_quat_xyzw (keeps dtype and device)."""
    return matrix_to_quat_xyzw(as_tensor(R))


def geodesic_angle_torch(R1: Any, R2: Any) -> torch.Tensor:
    """torch geodesic_angle (differentiable; usable as a rotation loss)."""
    R1 = as_tensor(R1)
    return geodesic_angle(R1, as_tensor(R2, like=R1))


def matrix_to_6d_torch(R: Any) -> torch.Tensor:
    """torch matrix_to_6d."""
    return matrix_to_6d(as_tensor(R))


def rotation_6d_to_matrix_torch(x: Any) -> torch.Tensor:
    """torch rotation_6d_to_matrix (differentiable Gram-Schmidt)."""
    return rotation_6d_to_matrix(as_tensor(x))


def quat_xyzw_to_6d_torch(q: Any) -> torch.Tensor:
    """torch quat_xyzw_to_6d (the policy's rotation representation)."""
    return quat_xyzw_to_6d(as_tensor(q))


def rotation_6d_to_quat_xyzw_torch(x: Any) -> torch.Tensor:
    """torch rotation_6d_to_quat_xyzw: canonical xyzw quaternions of 6D rotations."""
    return rotation_6d_to_quat_xyzw(as_tensor(x))
