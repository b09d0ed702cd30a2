"""Back-projection: hand-computed points, numpy/torch agreement, and the sources' own formulas."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from geomola.geometry import (
    backproject_np,
    backproject_torch,
    calvin_deproject_reference,
    decode_rlbench_depth_png,
    encode_rlbench_depth_png,
    intrinsics_from_fov,
    intrinsics_matrix,
    look_at_view_matrix,
    opencv_c2w_from_opengl_view,
    project_points,
    rlbench_depth_to_metres,
    rlbench_to_opencv,
)
from geomola.geometry.rotations import quat_xyzw_to_matrix

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"

CALVIN_STATIC = dict(
    eye=(2.871459009488717, -2.166602199425597, 2.555159848480571),
    target=(-0.026242351159453392, -0.0302329882979393, 0.3920000493526459),
    up=(0.4041403970338857, 0.22629790978217404, 0.8862616969685161),
)


def _simple_camera():
    K = intrinsics_matrix(100.0, 200.0, 2.0, 1.0)
    c2w = np.eye(4)
    c2w[:3, :3] = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]  # Rz(90) @ Rx(180): (x, y, z) -> (y, x, -z)
    c2w[:3, 3] = [1.0, 2.0, 3.0]
    return K, c2w


def _random_rigid(rng):
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(rng.normal(size=4))
    T[:3, 3] = rng.normal(size=3)
    return T


def test_backproject_hand_computed_pixels():
    K, c2w = _simple_camera()
    depth = np.ones((3, 4))
    depth[0, 3] = 2.0  # pixel (u=3, v=0): camera (0.02, -0.01, 2) -> world (0.99, 2.02, 1.0)
    depth[2, 0] = 4.0  # pixel (u=0, v=2): camera (-0.08, 0.02, 4) -> world (1.02, 1.92, -1.0)
    pts = backproject_np(depth, K, c2w)
    assert pts.shape == (3, 4, 3) and pts.dtype == np.float32
    np.testing.assert_allclose(pts[0, 3], [0.99, 2.02, 1.0], atol=1e-6)
    np.testing.assert_allclose(pts[2, 0], [1.02, 1.92, -1.0], atol=1e-6)
    # Principal point (u=2, v=1) at depth 1 lies on the optical axis: world (1, 2, 2).
    np.testing.assert_allclose(pts[1, 2], [1.0, 2.0, 2.0], atol=1e-6)


def test_backproject_invalid_depth_is_nan():
    K, c2w = _simple_camera()
    depth = np.ones((3, 4))
    depth[0, 0], depth[0, 1], depth[0, 2], depth[1, 0] = 0.0, -1.0, np.inf, np.nan
    valid = np.ones((3, 4), bool)
    valid[2, 3] = False
    pts = backproject_np(depth, K, c2w, valid=valid)
    bad = np.isnan(pts).any(-1)
    expected = np.zeros((3, 4), bool)
    expected[0, :3] = expected[1, 0] = expected[2, 3] = True
    np.testing.assert_array_equal(bad, expected)
    assert np.isnan(pts[bad]).all() and np.isfinite(pts[~bad]).all()
    pts_t = backproject_torch(torch.as_tensor(depth), K, c2w, valid=torch.as_tensor(valid))
    np.testing.assert_array_equal(torch.isnan(pts_t).any(-1).numpy(), expected)


def test_backproject_numpy_and_torch_agree_batched():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 3.0, size=(2, 3, 5, 6))
    K = intrinsics_matrix(rng.uniform(50, 80, size=(2, 3)), 60.0, 2.5, 2.0)
    c2w = np.stack([np.stack([_random_rigid(rng) for _ in range(3)]) for _ in range(2)])
    ref = backproject_np(depth, K, c2w)
    assert ref.shape == (2, 3, 5, 6, 3)
    out64 = backproject_torch(torch.as_tensor(depth), torch.as_tensor(K), torch.as_tensor(c2w))
    out32 = backproject_torch(torch.as_tensor(depth, dtype=torch.float32), K, c2w)
    assert out64.dtype == torch.float64 and out32.dtype == torch.float32
    np.testing.assert_allclose(out64.numpy(), ref, atol=1e-6)
    np.testing.assert_allclose(out32.numpy(), ref, atol=1e-5)
    # A shared camera broadcasts over a batch of depth maps.
    shared = backproject_np(depth[0], K[0, 0], c2w[0, 0])
    np.testing.assert_allclose(shared[1], backproject_np(depth[0, 1], K[0, 0], c2w[0, 0]))


def test_backproject_then_project_returns_pixel_indices():
    rng = np.random.default_rng(1)
    K = intrinsics_matrix(80.0, 75.0, 15.5, 11.0)
    c2w = _random_rigid(rng)
    depth = rng.uniform(0.3, 4.0, size=(24, 32))
    pts = backproject_np(depth, K, c2w).astype(np.float64).reshape(-1, 3)
    uv, z = project_points(pts, K, c2w)
    rows, cols = np.indices(depth.shape)
    np.testing.assert_allclose(uv, np.stack([cols.ravel(), rows.ravel()], -1), atol=1e-3)
    np.testing.assert_allclose(z, depth.ravel(), rtol=1e-5)


def test_rlbench_conversion_matches_pyrep_formula():
    rng = np.random.default_rng(2)
    H = W = 16
    K_rl = intrinsics_matrix(-22.17, -22.17, 8.0, 8.0)
    E = _random_rigid(rng)
    depth = rng.uniform(0.2, 3.0, size=(H, W))
    # PyRep: camera point ((u - cx) z / fx, (v - cy) z / fy, z) with the negative focals.
    v, u = np.indices((H, W))
    p = np.stack([(u - 8.0) * depth / -22.17, (v - 8.0) * depth / -22.17, depth], axis=-1)
    pyrep = p @ E[:3, :3].T + E[:3, 3]
    K_cv, c2w = rlbench_to_opencv(K_rl, E)
    np.testing.assert_allclose(backproject_np(depth, K_cv, c2w), pyrep, atol=1e-5)
    # Keeping RLBench's matrices as they are would mirror the cloud.
    assert np.abs(backproject_np(depth, np.abs(K_rl), E) - pyrep).max() > 0.1


def test_calvin_conversion_matches_calvin_deprojection():
    view = look_at_view_matrix(CALVIN_STATIC["eye"], CALVIN_STATIC["target"], CALVIN_STATIC["up"])
    K = intrinsics_from_fov(10.0, 200, 200)
    assert K[0, 0] == pytest.approx(1143.005, abs=1e-3)
    depth = np.random.default_rng(3).uniform(3.5, 6.0, size=(200, 200))
    ours = backproject_np(depth, K, opencv_c2w_from_opengl_view(view))
    ref = calvin_deproject_reference(depth, 10.0, view)
    np.testing.assert_allclose(ours, ref, atol=2e-5)
    # The gripper camera (84 px, fov 75) with a random pose, as CALVIN renders it.
    gview = look_at_view_matrix([0.3, -0.2, 0.8], [0.35, -0.1, 0.4], [0.0, 1.0, 0.0])
    gdepth = np.random.default_rng(4).uniform(0.05, 1.5, size=(84, 84))
    ours_g = backproject_np(gdepth, intrinsics_from_fov(75.0, 84, 84), opencv_c2w_from_opengl_view(gview))
    np.testing.assert_allclose(ours_g, calvin_deproject_reference(gdepth, 75.0, gview), atol=1e-5)


def test_calvin_real_frame_lands_table_and_blocks():
    path = DATA / "calvin" / "frames" / "episode_0358482.npz"
    if not path.exists():
        pytest.skip(f"real CALVIN sample not present at {path}")
    frame = np.load(path)
    view = look_at_view_matrix(CALVIN_STATIC["eye"], CALVIN_STATIC["target"], CALVIN_STATIC["up"])
    pts = backproject_np(
        frame["depth_static"], intrinsics_from_fov(10.0, 200, 200), opencv_c2w_from_opengl_view(view)
    ).reshape(-1, 3)
    counts, edges = np.histogram(pts[:, 2], bins=np.arange(0.2, 1.0, 0.01))
    assert edges[counts.argmax()] == pytest.approx(0.44, abs=0.011)  # the table plane
    for b in range(3):
        block = frame["scene_obs"][6 + 6 * b : 9 + 6 * b]
        assert np.linalg.norm(pts - block, axis=1).min() < 0.025


def test_depth_png_round_trip_exact_on_all_codes():
    codes = np.arange(2**24, dtype=np.uint32)
    rgb = np.stack([codes >> 16, (codes >> 8) & 255, codes & 255], -1).astype(np.uint8).reshape(4096, 4096, 3)
    d = decode_rlbench_depth_png(rgb)
    assert d.dtype == np.float32 and d.min() == 0.0 and d.max() == 1.0
    np.testing.assert_array_equal(encode_rlbench_depth_png(d), rgb)


def test_depth_png_known_values_and_metres():
    rgb = np.array([[[1, 0, 0], [0, 1, 0], [0, 0, 1], [255, 255, 255]]], dtype=np.uint8)
    d = decode_rlbench_depth_png(rgb)
    np.testing.assert_allclose(d[0], np.array([65536, 256, 1, 2**24 - 1]) / (2**24 - 1), rtol=1e-7)
    np.testing.assert_array_equal(encode_rlbench_depth_png([[0.5]]), [[[128, 0, 0]]])  # 8388607.5 -> up
    assert rlbench_depth_to_metres(np.float64(0.5), 0.01, 3.21) == pytest.approx(1.61)
    per_frame = rlbench_depth_to_metres(np.full((2, 1, 1), 0.25), np.array([0.0, 1.0]), np.array([4.0, 5.0]))
    np.testing.assert_allclose(per_frame[:, 0, 0], [1.0, 2.0])
    with pytest.raises(ValueError, match="uint8"):
        decode_rlbench_depth_png(np.zeros((2, 2, 3), np.float32))
    with pytest.raises(ValueError, match="non-finite"):
        encode_rlbench_depth_png([np.nan])


def test_real_rlbench_depth_png_round_trips():
    path = DATA / "rlbench" / "open_drawer" / "all_variations" / "episodes" / "episode0" / "front_depth" / "0.png"
    if not path.exists():
        pytest.skip(f"real RLBench sample not present at {path}")
    rgb = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    d = decode_rlbench_depth_png(rgb)
    assert 0.0 < d.min() and d.max() <= 1.0
    np.testing.assert_array_equal(encode_rlbench_depth_png(d), rgb)


def test_rlbench_depth_bgr_to_metres_agrees_with_the_float64_path():
    from geomola.geometry import rlbench_depth_bgr_to_metres

    rng = np.random.default_rng(3)
    d01 = rng.uniform(0, 1, (6, 7))
    d01[0, 0] = 1.0  # the far plane: nothing seen
    rgb = encode_rlbench_depth_png(d01)
    near, far = 0.01, 4.5
    expected = rlbench_depth_to_metres(decode_rlbench_depth_png(rgb).astype(np.float64), near, far)
    got = rlbench_depth_bgr_to_metres(rgb[..., ::-1], near, far)
    assert got.dtype == np.float32 and np.isnan(got[0, 0]) and np.isnan(got).sum() == 1
    ok = ~np.isnan(got)
    np.testing.assert_allclose(got[ok], expected[ok], rtol=3e-7, atol=1e-7)
    code = (rgb[1, 2].astype(np.int64) * [65536, 256, 1]).sum()  # one pixel by hand
    assert np.isclose(got[1, 2], near + code / (2**24 - 1) * (far - near), rtol=3e-7)
