"""Known answers of the code-to-motion statistics: motions and codes built by the test."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geomola.eval import code_motion as cm
from geomola.geometry.rotations import euler_xyz_to_quat_xyzw


def _episode(length: int = 10):
    """ee moves down 1 cm per frame and yaws 3 deg per frame; gripper closes at frame 5."""
    pose = np.zeros((length, 1, 7))
    pose[:, 0, 2] = 0.3 - 0.01 * np.arange(length)
    yaw = np.radians(3.0 * np.arange(length))
    pose[:, 0, 3:] = euler_xyz_to_quat_xyzw(np.stack([np.zeros(length), np.zeros(length), yaw], -1))
    grip = np.ones((length, 1))
    grip[5:] = 0.0
    return pose, grip


def test_episode_motion_translation_rotation_gripper_and_clamping():
    pose, grip = _episode()
    m = cm.episode_motion(pose, grip, horizon=2)
    np.testing.assert_allclose(m.translation[0, 0], [0, 0, -0.02], atol=1e-9)
    np.testing.assert_allclose(m.rotvec[0, 0], [0, 0, math.radians(6.0)], atol=1e-9)
    assert m.gripper_change[3, 0] == -1.0 and m.gripper_change[0, 0] == 0.0
    # frame 9 is clamped to itself; frame 8 to 9 (one step)
    np.testing.assert_allclose(m.translation[9, 0], 0, atol=1e-12)
    np.testing.assert_allclose(m.translation[8, 0], [0, 0, -0.01], atol=1e-9)
    assert m.complete.tolist() == [True] * 8 + [False] * 2


def test_consistency_of_known_motions_equals_hand_computation():
    s2 = 1 / math.sqrt(2)
    # code 0: +x, +y, (+x+y)/sqrt2, plus a still frame (left out): cosines 0, 1/sqrt2, 1/sqrt2
    # code 1: down, down, up: cosines 1, -1, -1
    tr = np.array(
        [
            [0.02, 0, 0],
            [0, 0.05, 0],
            [0.03 * s2, 0.03 * s2, 0],
            [0.0005, 0, 0],
            [0, 0, -0.03],
            [0, 0, -0.01],
            [0, 0, 0.04],
        ]
    )[:, None]
    labels = np.array([0, 0, 0, 0, 1, 1, 1])
    scores, counts, overall = cm.label_consistency(tr, labels)
    c0, c1 = (0 + 2 * s2) / 3, (1 - 1 - 1) / 3
    assert scores[0] == pytest.approx(c0) and scores[1] == pytest.approx(c1)
    assert counts == {0: 3, 1: 3}
    assert overall == pytest.approx((3 * c0 + 3 * c1) / 6)
    score, n = cm.pairwise_consistency(tr[:1])
    assert n == 1 and math.isnan(score)


def test_random_baseline_near_zero_for_isotropic_motions_and_real_codes_score_high():
    rng = np.random.default_rng(0)
    n = 6000
    tr = rng.normal(size=(n, 1, 3)) * 0.02
    # codes by octant of the direction: coherent within a code, the permuted baseline is not
    labels = (tr[:, 0, 0] > 0) * 4 + (tr[:, 0, 1] > 0) * 2 + (tr[:, 0, 2] > 0)
    scores, _, overall = cm.label_consistency(tr, labels)
    rand, rand_overall = cm.random_consistency(tr, labels, permutations=3, seed=1)
    assert abs(rand_overall) < 0.01
    assert all(abs(v) < 0.05 for v in rand.values())
    # within an octant E[u] = (1/2, 1/2, 1/2) (E|u_x| = 1/2 on the unit sphere), so the expected
    # pairwise cosine E[u_i . u_j] = |E u|^2 = 3/4
    assert overall == pytest.approx(0.75, abs=0.02)
    # the baseline is the same permutation each time (seeded)
    assert cm.random_consistency(tr, labels, permutations=3, seed=1)[1] == rand_overall


def test_labeling_motion_rows_and_descriptions():
    pose, grip = _episode(12)
    m = cm.episode_motion(pose, grip, horizon=3)
    labels = np.zeros(12, int)
    labels[2:5] = 1  # frames whose next 3 frames cross the gripper closing at frame 5
    out = cm.labeling_motion(m, labels, {0: [0], 1: [1]}, "position 0")
    assert [r.codes for r in out.codes] == [[0], [1]]
    row1 = next(r for r in out.codes if r.codes == [1])
    assert row1.count == 3
    np.testing.assert_allclose(row1.translation_mean[0], [0, 0, -0.03], atol=1e-9)
    assert row1.rotation_angle_deg[0] == pytest.approx(9.0)
    np.testing.assert_allclose(row1.rotation_axis[0], [0, 0, 1], atol=1e-9)
    assert row1.gripper_close_fraction[0] == 1.0
    assert row1.description == "down 3.0 cm, rotates 9 deg about +z, gripper closes"
    assert row1.consistency == pytest.approx(1.0)


def test_describe_arm_axes_and_still():
    assert cm.describe_arm(np.array([0.0, 0, 0.001]), 1.0, np.array([1.0, 0, 0]), 0, 0) == "still"
    assert (
        cm.describe_arm(np.array([0.031, -0.02, 0.001]), 0.0, np.array([1.0, 0, 0]), 0, 0.9)
        == "+x 3.1 cm, -y 2.0 cm, gripper opens"
    )
    assert (
        cm.describe_arm(np.zeros(3), 30.0, np.array([0.6, 0.0, 0.8]), 0, 0)
        == "rotates 30 deg about (+0.60, +0.00, +0.80)"
    )


def test_two_arms_describe_each_arm():
    tr = np.zeros((4, 2, 3))
    tr[:, 0, 2] = 0.02
    tr[:, 1, 0] = -0.03
    motion = cm.FrameMotion(tr, np.zeros((4, 2, 3)), np.zeros((4, 2)), np.ones(4, bool))
    row = cm.summarize_motion(motion, [3])
    assert row.description == "arm 0: up 2.0 cm; arm 1: -x 3.0 cm"
