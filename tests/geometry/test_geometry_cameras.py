"""Cameras: intrinsics, look-at views, OpenGL/RLBench conversions, projection, resizing."""

import math

import cv2
import numpy as np
import pytest
import torch

from geomola.geometry import (
    intrinsics_from_fov,
    intrinsics_matrix,
    invert_rigid,
    is_rigid,
    look_at_view_matrix,
    opencv_c2w_from_opengl_view,
    opengl_to_opencv_c2w,
    project_points,
    rlbench_to_opencv,
    scale_intrinsics,
)
from geomola.geometry.rotations import quat_xyzw_to_matrix


def _rigid(rng, n=None):
    shape = () if n is None else (n,)
    q = rng.normal(size=shape + (4,))
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = quat_xyzw_to_matrix(q)
    T[..., :3, 3] = rng.normal(size=shape + (3,))
    T[..., 3, 3] = 1
    return T


def test_intrinsics_matrix_layout_and_batching():
    K = intrinsics_matrix(100.0, 200.0, 3.0, 4.0)
    assert K.dtype == np.float64
    np.testing.assert_array_equal(K, [[100, 0, 3], [0, 200, 4], [0, 0, 1]])
    Kb = intrinsics_matrix([1.0, 2.0], 5.0, 0.0, 0.0)
    assert Kb.shape == (2, 3, 3) and Kb[1, 0, 0] == 2 and Kb[1, 1, 1] == 5


def test_intrinsics_from_fov_calvin_focal_lengths():
    K = intrinsics_from_fov(10.0, 200, 200)
    assert K[0, 0] == pytest.approx(1143.005, abs=1e-3) and K[1, 1] == K[0, 0]
    assert (K[0, 2], K[1, 2]) == (100.0, 100.0)
    Kg = intrinsics_from_fov(75.0, 84, 84)
    assert Kg[0, 0] == pytest.approx(54.735, abs=1e-3)
    Km = intrinsics_from_fov(90.0, 4, 6, centre="middle")
    assert Km[0, 0] == pytest.approx(2.0)  # 4 / (2 tan 45)
    assert (Km[0, 2], Km[1, 2]) == (2.5, 1.5)
    with pytest.raises(ValueError, match="centre"):
        intrinsics_from_fov(10, 20, 20, centre="corner")
    with pytest.raises(ValueError, match="fov"):
        intrinsics_from_fov(0, 20, 20)


def test_look_at_known_view_and_camera_axes():
    # Camera at z = 5 looking at the origin with y up: a pure translation by -5 along z.
    V = look_at_view_matrix([0, 0, 5], [0, 0, 0], [0, 1, 0])
    expected = np.eye(4)
    expected[2, 3] = -5
    np.testing.assert_allclose(V, expected, atol=1e-12)
    # The OpenCV camera's z axis points from eye to target; its y axis points against up.
    eye, target, up = np.array([2.0, -1.0, 3.0]), np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, 1.0])
    c2w = opencv_c2w_from_opengl_view(look_at_view_matrix(eye, target, up))
    assert is_rigid(c2w)
    fwd = (target - eye) / np.linalg.norm(target - eye)
    np.testing.assert_allclose(c2w[:3, 2], fwd, atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 3], eye, atol=1e-12)
    assert c2w[:3, 1] @ up < 0  # image rows go down in the world
    # The target projects to the principal point.
    K = intrinsics_matrix(50, 50, 31.5, 23.5)
    uv, depth = project_points(target[None], K, c2w)
    np.testing.assert_allclose(uv[0], [31.5, 23.5], atol=1e-9)
    assert depth[0] == pytest.approx(np.linalg.norm(target - eye))


def test_look_at_batched_matches_single():
    rng = np.random.default_rng(0)
    eye, target = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    V = look_at_view_matrix(eye, target, [0, 0, 1])
    for i in range(5):
        np.testing.assert_allclose(V[i], look_at_view_matrix(eye[i], target[i], [0, 0, 1]))
    with pytest.raises(ValueError, match="parallel"):
        look_at_view_matrix([0, 0, 1], [0, 0, 0], [0, 0, 1])


def test_opengl_to_opencv_flips_y_and_z_columns():
    T = _rigid(np.random.default_rng(1))
    out = opengl_to_opencv_c2w(T)
    np.testing.assert_allclose(out, T @ np.diag([1.0, -1, -1, 1]))
    out_t = opengl_to_opencv_c2w(torch.as_tensor(T))
    np.testing.assert_allclose(out_t.numpy(), out)


def test_invert_rigid_and_is_rigid():
    rng = np.random.default_rng(2)
    T = _rigid(rng, 6)
    np.testing.assert_allclose(invert_rigid(T) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(invert_rigid(torch.as_tensor(T)).numpy(), invert_rigid(T), atol=1e-12)
    assert is_rigid(T).all()
    mirrored = T[0] @ np.diag([1.0, 1, -1, 1])
    scaled = T[0] @ np.diag([1.1, 1, 1, 1])
    bad_row = T[0].copy()
    bad_row[3, 0] = 0.5
    assert not is_rigid(mirrored) and not is_rigid(scaled) and not is_rigid(bad_row)
    assert is_rigid(np.stack([T[0], mirrored])).tolist() == [True, False]


def test_rlbench_to_opencv_signs():
    K = intrinsics_matrix(-175.8386, -175.8386, 64, 64)
    E = _rigid(np.random.default_rng(3))
    K_cv, c2w = rlbench_to_opencv(K, E)
    np.testing.assert_allclose(K_cv, intrinsics_matrix(175.8386, 175.8386, 64, 64))
    np.testing.assert_allclose(c2w, E @ np.diag([-1.0, -1, 1, 1]))
    assert is_rigid(c2w)
    with pytest.raises(ValueError, match="signs"):
        rlbench_to_opencv(intrinsics_matrix(-10, 10, 4, 4), E)


def _render_blob(W, H, u, v, sigma=3.0):
    cols, rows = np.meshgrid(np.arange(W), np.arange(H))
    return np.exp(-((cols - u) ** 2 + (rows - v) ** 2) / (2 * sigma**2)).astype(np.float32)


def _centroid(img):
    rows, cols = np.indices(img.shape)
    return np.array([(cols * img).sum(), (rows * img).sum()]) / img.sum()


@pytest.mark.parametrize(
    "size, interp",
    [
        ((20, 15), cv2.INTER_AREA),
        ((40, 30), cv2.INTER_LINEAR),
        ((50, 30), cv2.INTER_LINEAR),
        ((160, 120), cv2.INTER_LINEAR),
    ],
)
def test_scale_intrinsics_matches_cv2_resize(size, interp):
    W, H = 80, 60
    K = intrinsics_matrix(70.0, 65.0, 39.0, 29.0)
    point = np.array([[0.12, -0.05, 1.3]])
    uv, _ = project_points(point, K, np.eye(4))
    image = _render_blob(W, H, *uv[0], sigma=3.0)
    resized = cv2.resize(image, size, interpolation=interp)
    sx, sy = size[0] / W, size[1] / H
    K2 = scale_intrinsics(K, sx, sy)
    uv2, _ = project_points(point, K2, np.eye(4))
    err = np.abs(_centroid(resized) - uv2[0])
    assert err.max() < 0.1, err
    # The naive scaling (cx * sx) misses by 0.5 (1 - s) px: the check above tells them apart.
    naive = K.copy()
    naive[0] *= sx
    naive[1] *= sy
    uv_naive, _ = project_points(point, naive, np.eye(4))
    if sx < 0.8:
        assert np.abs(_centroid(resized) - uv_naive[0]).max() > 0.2


def test_project_points_batched_and_torch():
    rng = np.random.default_rng(4)
    c2w = _rigid(rng, 3)
    K = intrinsics_matrix(100, 90, 32, 24)
    pts = rng.normal(size=(3, 7, 3))
    uv, depth = project_points(pts, K, c2w)
    assert uv.shape == (3, 7, 2) and depth.shape == (3, 7)
    uv_t, depth_t = project_points(torch.as_tensor(pts), torch.as_tensor(K), torch.as_tensor(c2w))
    np.testing.assert_allclose(uv_t.numpy(), uv)
    np.testing.assert_allclose(depth_t.numpy(), depth)
    # Same as transforming by hand, one point at a time.
    p_cam = np.linalg.inv(c2w[1]) @ np.append(pts[1, 2], 1.0)
    assert depth[1, 2] == pytest.approx(p_cam[2])
    assert uv[1, 2, 0] == pytest.approx(100 * p_cam[0] / p_cam[2] + 32)
    assert math.isclose(uv[1, 2, 1], 90 * p_cam[1] / p_cam[2] + 24)
