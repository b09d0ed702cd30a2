"""Camera models and conventions: intrinsics, OpenGL/pybullet views, RLBench cameras, projection.

The toolkit's cameras are OpenCV cameras (x right, y down, z forward, positive focal lengths)
with 3x3 intrinsics K and 4x4 camera-to-world extrinsics. A pixel (u, v) is (column, row) and
integer indices are used directly as coordinates (u = 0..W-1), as RLBench and CALVIN do.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from geomola.geometry._backend import as_float, check_tail, like, ops

Array = Any  # numpy array or torch tensor

# Right-multiplying a camera-to-world matrix by diag(1, -1, -1, 1) flips its camera y and z
# axes: OpenGL cameras (y up, looking down -z) become OpenCV cameras (y down, looking down +z).
_GL_TO_CV_COLUMNS = (1.0, -1.0, -1.0, 1.0)


def intrinsics_matrix(fx: Any, fy: Any, cx: Any, cy: Any) -> np.ndarray:
    """Pinhole intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], float64, broadcast over inputs."""
    fx, fy, cx, cy = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in (fx, fy, cx, cy)))
    K = np.zeros(fx.shape + (3, 3), dtype=np.float64)
    K[..., 0, 0], K[..., 1, 1] = fx, fy
    K[..., 0, 2], K[..., 1, 2] = cx, cy
    K[..., 2, 2] = 1.0
    return K


def intrinsics_from_fov(fov_y_deg: float, height: int, width: int, centre: str = "half") -> np.ndarray:
    """Intrinsics of a square-pixel camera with vertical field of view fov_y_deg (pybullet, MuJoCo).

    f = H / (2 tan(fov/2)) for both axes. centre="half" puts the principal point at
    (W//2, H//2), CALVIN's choice with integer pixel indices; "middle" at ((W-1)/2, (H-1)/2),
    the exact image centre in that convention.
    """
    if not 0.0 < fov_y_deg < 180.0:
        raise ValueError(f"fov_y_deg: must be in (0, 180) degrees, got {fov_y_deg}")
    if height <= 0 or width <= 0:
        raise ValueError(f"image size: height and width must be positive, got {height}x{width}")
    f = height / (2.0 * math.tan(math.radians(fov_y_deg) / 2.0))
    if centre == "half":
        cx, cy = float(width // 2), float(height // 2)
    elif centre == "middle":
        cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    else:
        raise ValueError(f"centre: expected 'half' or 'middle', got {centre!r}")
    return intrinsics_matrix(f, f, cx, cy)


def look_at_view_matrix(eye: Any, target: Any, up: Any) -> np.ndarray:
    """OpenGL world-to-camera look-at matrix (camera looks down -z, y up), as pybullet builds it.

    Returns the 4x4 matrix M with x_cam = M @ x_world. pybullet's computeViewMatrix returns
    the same matrix flattened column-major: np.reshape(flat, (4, 4)).T equals M.
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    for name, v in (("eye", eye), ("target", target), ("up", up)):
        check_tail(v, (3,), name)
    f = target - eye
    f_norm = np.linalg.norm(f, axis=-1, keepdims=True)
    if np.any(f_norm < 1e-12):
        raise ValueError("look_at_view_matrix: eye and target coincide")
    f = f / f_norm
    up_norm = np.linalg.norm(up, axis=-1, keepdims=True)
    if np.any(up_norm < 1e-12):
        raise ValueError("look_at_view_matrix: up is a zero vector")
    s = np.cross(f, up / up_norm)
    s_norm = np.linalg.norm(s, axis=-1, keepdims=True)
    if np.any(s_norm < 1e-12):
        raise ValueError("look_at_view_matrix: up is parallel to the viewing direction")
    s = s / s_norm
    u = np.cross(s, f)
    shape = np.broadcast_shapes(eye.shape, s.shape)
    M = np.zeros(shape[:-1] + (4, 4), dtype=np.float64)
    M[..., 0, :3], M[..., 1, :3], M[..., 2, :3] = s, u, -f
    eye = np.broadcast_to(eye, shape)
    M[..., 0, 3] = -np.sum(s * eye, axis=-1)
    M[..., 1, 3] = -np.sum(u * eye, axis=-1)
    M[..., 2, 3] = np.sum(f * eye, axis=-1)
    M[..., 3, 3] = 1.0
    return M


def invert_rigid(T: Array) -> Array:
    """Inverse of rigid 4x4 transforms: [R^T, -R^T t] (exact, no general matrix inverse)."""
    T = as_float(T)
    check_tail(T, (4, 4), "transform")
    xp = ops(T)
    Rt = T[..., :3, :3].swapaxes(-1, -2)
    out = xp.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def opengl_to_opencv_c2w(c2w_gl: Array) -> Array:
    """OpenGL camera-to-world (y up, looking down -z) to OpenCV (y down, looking down +z)."""
    c2w_gl = as_float(c2w_gl)
    check_tail(c2w_gl, (4, 4), "camera-to-world")
    return c2w_gl * like(_GL_TO_CV_COLUMNS, c2w_gl)


def opencv_c2w_from_opengl_view(view: Array) -> Array:
    """OpenCV camera-to-world from an OpenGL world-to-camera (view) matrix."""
    view = as_float(view)
    check_tail(view, (4, 4), "view matrix")
    return opengl_to_opencv_c2w(ops(view).inv(view))


def rlbench_to_opencv(intrinsics: Any, extrinsics: Any) -> tuple[np.ndarray, np.ndarray]:
    """RLBench camera (negative focal lengths, PyRep's deprojection) to (K, c2w) in OpenCV form.

    PyRep maps pixel (u, v) at depth z to E[:3, :3] ((u-cx) z/fx, (v-cy) z/fy, z) + E[:3, 3].
    With K' = K with |fx|, |fy| and c2w = E @ diag(sign fx, sign fy, 1, 1), the OpenCV
    back-projection gives the same world points. Both signs must agree, or c2w is a reflection.
    """
    K = np.asarray(intrinsics, dtype=np.float64)
    E = np.asarray(extrinsics, dtype=np.float64)
    check_tail(K, (3, 3), "RLBench intrinsics")
    check_tail(E, (4, 4), "RLBench extrinsics")
    sx, sy = np.sign(K[..., 0, 0]), np.sign(K[..., 1, 1])
    if np.any(sx == 0) or np.any(sy == 0):
        raise ValueError("RLBench intrinsics: a focal length is zero")
    if np.any(sx != sy):
        raise ValueError("RLBench intrinsics: fx and fy have different signs (mirrored camera)")
    if np.any(K[..., 0, 1] != 0):
        raise ValueError("RLBench intrinsics: non-zero skew is not a PyRep camera")
    K_cv = K.copy()
    K_cv[..., 0, 0] = np.abs(K[..., 0, 0])
    K_cv[..., 1, 1] = np.abs(K[..., 1, 1])
    flip = np.stack([sx, sy, np.ones_like(sx), np.ones_like(sx)], axis=-1)
    c2w = E * flip[..., None, :]
    return K_cv, c2w


def scale_intrinsics(K: Array, sx: float, sy: float) -> Array:
    """Intrinsics after resizing the image by sx (width) and sy (height), as cv2.resize does.

    Pixel centres map as u' = (u + 0.5) sx - 0.5, so fx' = sx fx, cx' = (cx + 0.5) sx - 0.5.
    """
    if sx <= 0 or sy <= 0:
        raise ValueError(f"scale_intrinsics: scale factors must be positive, got {sx}, {sy}")
    K = as_float(K)
    check_tail(K, (3, 3), "intrinsics")
    out = K * 1.0
    out[..., 0, :2] = K[..., 0, :2] * sx
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out


def is_rigid(T: Array, atol: float = 1e-4) -> Array:
    """Whether each 4x4 is a rigid transform: orthonormal rotation, det +1, last row (0, 0, 0, 1)."""
    T = as_float(T)
    check_tail(T, (4, 4), "transform")
    xp = ops(T)
    R = T[..., :3, :3]
    orth_err = xp.amax(xp.abs(R.swapaxes(-1, -2) @ R - xp.eye_like(R, 3)), axis=(-2, -1))
    row_err = xp.amax(xp.abs(T[..., 3, :] - like((0.0, 0.0, 0.0, 1.0), T)), axis=-1)
    return (orth_err <= atol) & (xp.abs(xp.det(R) - 1) <= atol) & (row_err <= atol)


def project_points(points_world: Array, K: Array, c2w: Array) -> tuple[Array, Array]:
    """Pixel coordinates (..., N, 2) and camera depth (..., N) of world points (..., N, 3).

    Points behind the camera (depth <= 0) get meaningless uv: mask them with depth.
    """
    points_world, K, c2w = as_float(points_world), as_float(K), as_float(c2w)
    check_tail(points_world, (3,), "points")
    check_tail(K, (3, 3), "intrinsics")
    check_tail(c2w, (4, 4), "camera-to-world")
    R, t = c2w[..., :3, :3], c2w[..., None, :3, 3]
    p_cam = (points_world - t) @ R  # row vectors: R^T (p - t)
    uvw = p_cam @ K.swapaxes(-1, -2)
    return uvw[..., :2] / uvw[..., 2:3], p_cam[..., 2]
