"""The seeded end-effector env: deterministic resets, ALOHA joint layout, weld tracking, rewards."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco", reason="mujoco is not installed (pip install 'geomola[sim]')")
pytest.importorskip("gym_aloha", reason="gym-aloha is not installed (pip install 'geomola[sim]')")

from geomola.errors import ConfigError  # noqa: E402
from geomola.geometry.rotations import quat_angle_xyzw  # noqa: E402
from geomola.sim.aloha_env import (  # noqa: E402
    AlohaSimEnv,
    finger_to_gripper,
    gripper_to_finger,
    sample_object_poses,
)
from geomola.sim.scripted import axis_angle_quat  # noqa: E402

pytestmark = pytest.mark.sim

START_ARM_POSE = [0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239]


def _rollout(env: AlohaSimEnv, seed: int, steps: int = 30) -> np.ndarray:
    env.reset(seed)
    target = env.mocap_target()
    target[:, 2] -= 0.05
    target[:, 7] = 1.0
    for _ in range(steps):
        env.step(target)
    return np.concatenate([env.data.qpos.copy(), env.data.qvel.copy()])


def test_reset_is_deterministic_by_seed():
    a = AlohaSimEnv("insertion", render=False)
    b = AlohaSimEnv("insertion", render=False)
    np.testing.assert_array_equal(_rollout(a, 7), _rollout(b, 7))
    np.testing.assert_array_equal(_rollout(a, 7), _rollout(a, 7))  # the same env again
    a.reset(7)
    peg7 = a.object_pose("red_peg_joint")
    a.reset(8)
    assert not np.allclose(peg7, a.object_pose("red_peg_joint"))


def test_object_poses_follow_gym_aloha_ranges():
    xs, ys = [], []
    for seed in range(200):
        cube = sample_object_poses("transfer-cube", seed)["red_box_joint"]
        xs.append(cube[0])
        ys.append(cube[1])
        assert cube[2] == 0.05 and list(cube[3:]) == [1.0, 0.0, 0.0, 0.0]
    assert 0.0 <= min(xs) < 0.02 and 0.18 < max(xs) <= 0.2
    assert 0.4 <= min(ys) < 0.42 and 0.58 < max(ys) <= 0.6
    ins = sample_object_poses("insertion", 3)
    assert 0.1 <= ins["red_peg_joint"][0] <= 0.2 and -0.2 <= ins["blue_socket_joint"][0] <= -0.1


def test_qpos_layout_and_gripper_normalisation():
    env = AlohaSimEnv("transfer-cube", render=False, settle_steps=0)
    q = env.qpos()
    assert q.shape == (14,) and env.qvel().shape == (14,)
    np.testing.assert_allclose(q[0:6], START_ARM_POSE[:6])
    np.testing.assert_allclose(q[7:13], START_ARM_POSE[:6])
    # finger 0.02239 m is (0.02239 - 0.01844) / (0.058 - 0.01844) of the way open
    np.testing.assert_allclose(q[[6, 13]], (0.02239 - 0.01844) / 0.03956, atol=1e-9)
    np.testing.assert_allclose(gripper_to_finger([0.0, 1.0]), [0.01844, 0.058])
    np.testing.assert_allclose(finger_to_gripper(gripper_to_finger(0.37)), 0.37)
    assert env.reward() == 0
    # after the default settling the arms have barely moved and the cube rests on the table
    settled = AlohaSimEnv("transfer-cube", render=False)
    np.testing.assert_allclose(settled.qpos()[[0, 1, 2, 7, 8, 9]], [0, -0.96, 1.16] * 2, atol=0.01)
    assert settled.object_pose("red_box_joint")[2] == pytest.approx(0.02, abs=1e-4)
    assert np.abs(settled.data.qvel[16:]).max() < 1e-3


def test_welds_track_position_and_orientation():
    env = AlohaSimEnv("transfer-cube", render=False)
    target = env.mocap_target()
    target[0, :3], target[0, 3:7] = [-0.1, 0.5, 0.23], axis_angle_quat((1, 0, 0), 90)
    target[1, :3], target[1, 3:7] = [0.1, 0.5, 0.15], axis_angle_quat((0, 1, 0), -60)
    for _ in range(150):
        env.step(target)
    ee = env.ee_pose()
    assert np.linalg.norm(ee[:, :3] - target[:, :3], axis=1).max() < 3e-3
    # with gym-aloha's torque scale of 1 this is about 5.5 degrees on MuJoCo 3
    assert np.rad2deg(quat_angle_xyzw(ee[:, 3:], target[:, 3:7])).max() < 0.5


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(ConfigError, match="unknown ALOHA sim task"):
        AlohaSimEnv("stack-blocks", render=False)
    with pytest.raises(ConfigError, match="no camera 'nope'"):
        AlohaSimEnv("transfer-cube", camera="nope", render=False)
    env = AlohaSimEnv("transfer-cube", render=False)
    with pytest.raises(ValueError, match=r"\(2, 8\)"):
        env.step(np.zeros(16))


def test_static_cameras():
    static = {
        cam: AlohaSimEnv("transfer-cube", camera=cam, render=False).camera_is_static()
        for cam in ("top", "angle", "left_pillar", "front_close", "left_wrist")
    }
    assert static == {"top": True, "angle": True, "left_pillar": True, "front_close": False, "left_wrist": False}


def test_render_shapes_and_dtypes(gl_ok):
    with AlohaSimEnv("transfer-cube", height=48, width=64) as env:
        rgb, depth = env.render()
        assert rgb.shape == (48, 64, 3) and rgb.dtype == np.uint8
        assert depth.shape == (48, 64) and depth.dtype == np.float32
        # the top camera is 0.8 m above the table: the image centre is the table, 0.8 m away
        assert depth[24, 32] == pytest.approx(0.8, abs=2e-3)
        rgb2, depth2 = env.render()
        np.testing.assert_array_equal(rgb, rgb2)
