"""Rotations: quaternion round trips, pybullet Euler angles, 6D, slerp, angles."""

import math

import numpy as np
import pytest
import torch

from geomola.geometry import (
    axis_angle_from_matrix,
    euler_xyz_to_matrix,
    euler_xyz_to_quat_xyzw,
    geodesic_angle,
    geodesic_angle_np,
    geodesic_angle_torch,
    matrix_to_6d_np,
    matrix_to_6d_torch,
    matrix_to_euler_xyz,
    matrix_to_quat_xyzw,
    matrix_to_quat_xyzw_torch,
    quat_angle_xyzw,
    quat_multiply_xyzw,
    quat_normalize,
    quat_slerp_xyzw,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_6d_np,
    quat_xyzw_to_euler_xyz,
    quat_xyzw_to_matrix,
    quat_xyzw_to_matrix_torch,
    quat_xyzw_to_wxyz,
    rotation_6d_to_matrix_np,
    rotation_6d_to_matrix_torch,
    rotation_6d_to_quat_xyzw_np,
    rpy_matrix,
)

S = math.sqrt(0.5)


def Rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _axis_rotation(axis, angle):
    """Rodrigues' formula, independent of the quaternion code."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def test_quaternion_known_matrix_and_order_swaps():
    q = np.array([0.0, 0.0, S, S])  # 90 degrees about z
    np.testing.assert_allclose(quat_xyzw_to_matrix(q), Rz(math.pi / 2), atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_matrix([S, 0, 0, S]), Rx(math.pi / 2), atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_matrix(2 * q), Rz(math.pi / 2), atol=1e-12)  # normalised
    wxyz = quat_xyzw_to_wxyz(np.array([1.0, 2, 3, 4]))
    np.testing.assert_array_equal(wxyz, [4, 1, 2, 3])
    np.testing.assert_array_equal(quat_wxyz_to_xyzw(wxyz), [1, 2, 3, 4])
    with pytest.raises(ValueError, match="zero-norm"):
        quat_normalize(np.zeros(4))


def test_quaternion_round_trips_random_and_near_180():
    rng = np.random.default_rng(0)
    q = quat_normalize(rng.normal(size=(200, 4)))
    R = quat_xyzw_to_matrix(q)
    q2 = matrix_to_quat_xyzw(R)
    assert (q2[:, 3] >= 0).all()
    np.testing.assert_allclose(np.abs((q * q2).sum(-1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_matrix(q2), R, atol=1e-12)
    # 180 degrees and within 1e-9 rad of it, about random axes: w ~ 0, pivots on x, y or z.
    axes = rng.normal(size=(60, 3))
    for angle in (math.pi, math.pi - 1e-9, math.pi - 1e-4):
        Rs = np.stack([_axis_rotation(a, angle) for a in axes])
        qs = matrix_to_quat_xyzw(Rs)
        np.testing.assert_allclose(quat_xyzw_to_matrix(qs), Rs, atol=1e-9)
        axis, ang = axis_angle_from_matrix(Rs)
        np.testing.assert_allclose(ang, angle, atol=1e-8)
        unit = axes / np.linalg.norm(axes, axis=1, keepdims=True)
        np.testing.assert_allclose(np.abs((axis * unit).sum(-1)), 1.0, atol=1e-8)


def test_quaternion_torch_twins_agree():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(10, 4))
    Rt = quat_xyzw_to_matrix_torch(torch.as_tensor(q, dtype=torch.float32))
    assert Rt.dtype == torch.float32
    np.testing.assert_allclose(Rt.numpy(), quat_xyzw_to_matrix(q), atol=1e-6)
    qt = matrix_to_quat_xyzw_torch(torch.as_tensor(quat_xyzw_to_matrix(q)))
    np.testing.assert_allclose(qt.numpy(), matrix_to_quat_xyzw(quat_xyzw_to_matrix(q)), atol=1e-12)


def test_quat_multiply_composes_matrices():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(5, 4)), rng.normal(size=(5, 4))
    np.testing.assert_allclose(
        quat_xyzw_to_matrix(quat_multiply_xyzw(a, b)), quat_xyzw_to_matrix(a) @ quat_xyzw_to_matrix(b), atol=1e-12
    )


def test_euler_hand_computed_cases():
    R = euler_xyz_to_matrix([0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # x rotates to y
    a, b, c = 0.3, -0.7, 2.1
    np.testing.assert_allclose(euler_xyz_to_matrix([a, b, c]), Rz(c) @ Ry(b) @ Rx(a), atol=1e-12)
    np.testing.assert_allclose(rpy_matrix(a, b, c), Rz(c) @ Ry(b) @ Rx(a), atol=1e-12)
    # pybullet's getQuaternionFromEuler of these simple angles.
    np.testing.assert_allclose(euler_xyz_to_quat_xyzw([0, 0, math.pi / 2]), [0, 0, S, S], atol=1e-12)
    np.testing.assert_allclose(euler_xyz_to_quat_xyzw([math.pi / 2, 0, 0]), [S, 0, 0, S], atol=1e-12)


def test_euler_round_trips_and_gimbal_lock():
    rng = np.random.default_rng(3)
    e = np.stack(
        [rng.uniform(-math.pi, math.pi, 300), rng.uniform(-1.5, 1.5, 300), rng.uniform(-math.pi, math.pi, 300)], -1
    )
    np.testing.assert_allclose(matrix_to_euler_xyz(euler_xyz_to_matrix(e)), e, atol=1e-9)
    q = euler_xyz_to_quat_xyzw(e)
    np.testing.assert_allclose(quat_xyzw_to_matrix(q), euler_xyz_to_matrix(e), atol=1e-12)
    np.testing.assert_allclose(quat_xyzw_to_euler_xyz(q), e, atol=1e-9)
    for pitch in (math.pi / 2, -math.pi / 2):
        R = euler_xyz_to_matrix([0.4, pitch, -1.1])
        e2 = matrix_to_euler_xyz(R)
        assert e2[0] == 0.0 and e2[1] == pytest.approx(pitch)
        np.testing.assert_allclose(euler_xyz_to_matrix(e2), R, atol=1e-9)
    et = torch.as_tensor(e)
    np.testing.assert_allclose(matrix_to_euler_xyz(euler_xyz_to_matrix(et)).numpy(), e, atol=1e-9)


def test_6d_round_trip_and_gram_schmidt():
    rng = np.random.default_rng(4)
    R = quat_xyzw_to_matrix(rng.normal(size=(50, 4)))
    x = matrix_to_6d_np(R)
    assert x.shape == (50, 6)
    np.testing.assert_array_equal(x[:, :3], R[:, :, 0])
    np.testing.assert_array_equal(x[:, 3:], R[:, :, 1])
    np.testing.assert_allclose(rotation_6d_to_matrix_np(x), R, atol=1e-12)
    # A non-orthonormal input becomes the nearest frame keeping column 0's direction.
    raw = np.array([2.0, 0.0, 0.0, 1.0, 3.0, 0.0])
    np.testing.assert_allclose(rotation_6d_to_matrix_np(raw), np.eye(3), atol=1e-12)
    Rn = rotation_6d_to_matrix_np(rng.normal(size=(20, 6)))
    np.testing.assert_allclose(Rn.transpose(0, 2, 1) @ Rn, np.broadcast_to(np.eye(3), Rn.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rn), 1.0, atol=1e-12)
    q = matrix_to_quat_xyzw(R)
    np.testing.assert_allclose(rotation_6d_to_quat_xyzw_np(quat_xyzw_to_6d_np(q)), q, atol=1e-12)


def test_6d_torch_matches_numpy_and_is_differentiable():
    rng = np.random.default_rng(5)
    x = torch.tensor(rng.normal(size=(8, 6)), requires_grad=True)
    R = rotation_6d_to_matrix_torch(x)
    np.testing.assert_allclose(R.detach().numpy(), rotation_6d_to_matrix_np(x.detach().numpy()), atol=1e-12)
    np.testing.assert_allclose(matrix_to_6d_torch(R).detach().numpy(), matrix_to_6d_np(R.detach().numpy()))
    loss = geodesic_angle_torch(R, torch.eye(3, dtype=R.dtype).expand_as(R)).sum()
    loss.backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_slerp_endpoints_and_midpoint():
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    q1 = euler_xyz_to_quat_xyzw([0.0, 0.0, 1.2])
    np.testing.assert_allclose(quat_slerp_xyzw(q0, q1, 0.0), q0, atol=1e-12)
    np.testing.assert_allclose(quat_slerp_xyzw(q0, q1, 1.0), q1, atol=1e-12)
    mid = quat_slerp_xyzw(q0, q1, 0.5)
    assert quat_angle_xyzw(q0, mid) == pytest.approx(0.6)
    np.testing.assert_allclose(quat_xyzw_to_matrix(mid), Rz(0.6), atol=1e-12)
    # -q1 is the same rotation: the shorter arc gives the same answer.
    np.testing.assert_allclose(quat_slerp_xyzw(q0, -q1, 0.5), mid, atol=1e-12)
    ts = np.array([0.0, 0.25, 1.0])
    out = quat_slerp_xyzw(np.broadcast_to(q0, (3, 4)), np.broadcast_to(q1, (3, 4)), ts)
    np.testing.assert_allclose(quat_angle_xyzw(q0, out), 1.2 * ts, atol=1e-12)
    near = euler_xyz_to_quat_xyzw([0.0, 1e-9, 0.0])
    assert np.isfinite(quat_slerp_xyzw(q0, near, 0.5)).all()


def test_geodesic_angle_known_rotations():
    assert geodesic_angle_np(np.eye(3), Rz(0.3)) == pytest.approx(0.3)
    assert geodesic_angle_np(Rx(0.2) @ Ry(0.1), Rx(0.2) @ Ry(0.1) @ Rz(-1.0)) == pytest.approx(1.0)
    assert geodesic_angle_np(np.eye(3), Rx(math.pi)) == pytest.approx(math.pi)
    assert geodesic_angle_np(np.eye(3), Rx(1e-7)) == pytest.approx(1e-7, rel=1e-6)  # acos would fail
    Rs = np.stack([Rz(0.3), Ry(2.0)])
    np.testing.assert_allclose(geodesic_angle(Rs, np.eye(3)), [0.3, 2.0])
    np.testing.assert_allclose(
        geodesic_angle_torch(torch.as_tensor(Rs), torch.eye(3, dtype=torch.float64)).numpy(), [0.3, 2.0]
    )
    q1, q2 = matrix_to_quat_xyzw(Rx(0.5)), matrix_to_quat_xyzw(Rx(0.5) @ Ry(-0.4))
    assert quat_angle_xyzw(q1, q2) == pytest.approx(0.4)
    assert quat_angle_xyzw(q1, -q1) == pytest.approx(0.0, abs=1e-12)


def test_axis_angle_known_and_identity():
    axis, angle = axis_angle_from_matrix(Ry(0.7))
    np.testing.assert_allclose(axis, [0, 1, 0], atol=1e-12)
    assert angle == pytest.approx(0.7)
    axis, angle = axis_angle_from_matrix(np.eye(3))
    np.testing.assert_array_equal(axis, [1, 0, 0])
    assert angle == 0.0
