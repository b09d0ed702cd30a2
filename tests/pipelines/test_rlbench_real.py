"""The RLBench converter against the three real open_drawer demos in ../shared/data."""

from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest

import geomola
from geomola.geometry import project_points
from geomola.pipelines.safe_pickle import load_restricted


def independent_peract_keyposes(obs) -> list[int]:
    """PerAct's keypose rule, written again from FORMATS.md's description, frame by frame."""
    n = len(obs)
    out, buffer = [], 0
    prev = obs[0].gripper_open
    for i, o in enumerate(obs):
        # Python's negative indices wrap exactly as in PerAct's list-based implementation.
        same = (
            i < n - 2
            and o.gripper_open == obs[i + 1].gripper_open
            and o.gripper_open == obs[i - 1].gripper_open
            and obs[i - 2].gripper_open == obs[i - 1].gripper_open
        )
        is_stopped = buffer <= 0 and bool(np.allclose(o.joint_velocities, 0, atol=0.1)) and i != n - 2 and same
        buffer = 4 if is_stopped else buffer - 1
        if i != 0 and (o.gripper_open != prev or i == n - 1 or is_stopped):
            out.append(i)
        prev = o.gripper_open
    if len(out) > 1 and out[-1] - 1 == out[-2]:
        out.pop(-2)
    return out


def _episodes(rlbench_sample):
    return sorted((rlbench_sample / "all_variations" / "episodes").iterdir(), key=lambda p: int(p.name[7:]))


def test_keyposes_equal_independent_implementation(rlbench_converted, rlbench_sample):
    ds = geomola.open_dataset(rlbench_converted)
    for rec, ep_dir in zip(ds.episodes, _episodes(rlbench_sample)):
        demo = load_restricted(ep_dir / "low_dim_obs.pkl")
        expected = independent_peract_keyposes(demo._observations)
        assert rec.keyposes == expected
        assert 2 <= len(expected) <= 6  # the paper's table lists about 3 for open_drawer


def test_front_pointmap_equals_source_formula(rlbench_converted, rlbench_sample):
    ds = geomola.open_dataset(rlbench_converted)
    ep_dir = _episodes(rlbench_sample)[0]
    obs = load_restricted(ep_dir / "low_dim_obs.pkl")._observations
    for t in (0, 60, len(obs) - 1):
        bgr = cv2.imread(str(ep_dir / "front_depth" / f"{t}.png"))
        r, g, b = (bgr[..., 2].astype(np.float64), bgr[..., 1].astype(np.float64), bgr[..., 0].astype(np.float64))
        misc = obs[t].misc
        near, far = misc["front_camera_near"], misc["front_camera_far"]
        z = near + (r * 65536 + g * 256 + b) / (2**24 - 1) * (far - near)
        K, E = misc["front_camera_intrinsics"], misc["front_camera_extrinsics"]
        v, u = np.meshgrid(np.arange(z.shape[0]), np.arange(z.shape[1]), indexing="ij")
        cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)
        world = cam @ E[:3, :3].T + E[:3, 3]
        stored = ds.episode(0).pointmap("front", t)
        ok = np.isfinite(stored[..., 0])
        assert ok.mean() > 0.95
        # float16 keeps 11 significant bits: relative error below 2^-11 of the coordinate
        np.testing.assert_allclose(stored[ok], world[ok], rtol=2**-10, atol=1e-3)


def test_end_effector_projects_onto_the_gripper(rlbench_converted):
    ds = geomola.open_dataset(rlbench_converted)
    for i in range(len(ds)):
        ep = ds.episode(i)
        for t in ep.keyposes:
            pos = ep["ee_pose"][t, 0, :3].astype(np.float64)
            uv, depth = project_points(
                pos[None], ep.intrinsics("front", t).astype(np.float64), ep.extrinsics("front", t).astype(np.float64)
            )
            u, v = np.round(uv[0]).astype(int)
            assert depth[0] > 0 and 0 <= u < 128 and 0 <= v < 128
            window = ep.pointmap("front", t)[max(v - 5, 0) : v + 6, max(u - 5, 0) : u + 6].reshape(-1, 3)
            dist = np.linalg.norm(window - pos, axis=1)
            # within 5 px of the projection lies a point of the gripper's fingers (< 5 cm from the TCP);
            # a mirrored or transposed camera lands on the cabinet or the wall, metres away
            assert np.nanmin(dist) < 0.05, (i, t, np.nanmin(dist))


def test_instructions_and_variation_match_the_pickles(rlbench_converted, rlbench_sample):
    ds = geomola.open_dataset(rlbench_converted)
    for rec, ep_dir in zip(ds.episodes, _episodes(rlbench_sample)):
        with open(ep_dir / "variation_descriptions.pkl", "rb") as f:
            assert rec.instructions == pickle.load(f)
        with open(ep_dir / "variation_number.pkl", "rb") as f:
            assert rec.variation == pickle.load(f)
        assert rec.task == "open_drawer"


def test_frames_and_cameras_follow_the_contract(rlbench_converted):
    ds = geomola.open_dataset(rlbench_converted)
    assert [r.length for r in ds.episodes] == [125, 108, 105]
    ep = ds.episode(2)
    K = ep.intrinsics("front", 0)
    assert K[0, 0] == pytest.approx(175.8385604, rel=1e-6) and K[1, 1] > 0
    E = ep.extrinsics("front", 0).astype(np.float64)
    assert np.linalg.det(E[:3, :3]) == pytest.approx(1.0, abs=1e-5)
    pose = ep["ee_pose"]
    assert pose.shape == (105, 1, 7)
    np.testing.assert_allclose(np.linalg.norm(pose[..., 3:], axis=-1), 1.0, atol=1e-4)
    assert set(np.unique(ep["gripper"])) <= {0.0, 1.0}
    assert ep["extras/ignore_collisions"].shape == (105, 1)
