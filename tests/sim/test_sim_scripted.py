"""Scripted waypoint policies: interpolation known answers, and success rates (slow)."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("mujoco", reason="mujoco is not installed (pip install 'geomola[sim]')")
pytest.importorskip("gym_aloha", reason="gym-aloha is not installed (pip install 'geomola[sim]')")

from geomola.sim.scripted import Waypoint, WaypointTrajectory, axis_angle_quat  # noqa: E402

pytestmark = pytest.mark.sim


def _wp(t, xyz, deg, g):
    return Waypoint(t, np.asarray(xyz, float), axis_angle_quat((0, 0, 1), deg), g)


def test_waypoints_interpolate_linearly_and_by_slerp():
    traj = WaypointTrajectory([_wp(10, [0, 0, 0], 0, 0.0), _wp(30, [0.2, -0.4, 0.1], 90, 1.0)])
    mid = traj(20)
    np.testing.assert_allclose(mid[:3], [0.1, -0.2, 0.05])
    np.testing.assert_allclose(mid[3:7], axis_angle_quat((0, 0, 1), 45), atol=1e-12)
    assert mid[7] == pytest.approx(0.5)
    np.testing.assert_allclose(traj(15)[3:7], axis_angle_quat((0, 0, 1), 22.5), atol=1e-12)
    np.testing.assert_allclose(traj(0), traj(10))  # held before the first waypoint
    np.testing.assert_allclose(traj(99), traj(30))  # and after the last
    cut = traj.truncated(20)
    assert [w.t for w in cut.waypoints] == [10, 20]
    np.testing.assert_allclose(cut(20), mid)
    longer = cut.extended([_wp(40, [1, 1, 1], 0, 0.0)])
    np.testing.assert_allclose(longer(30)[:3], (mid[:3] + 1) / 2)
    with pytest.raises(ValueError, match="increase strictly"):
        cut.extended([_wp(20, [0, 0, 0], 0, 0)])
    with pytest.raises(ValueError, match="increase strictly"):
        WaypointTrajectory([_wp(5, [0, 0, 0], 0, 0), _wp(5, [0, 0, 0], 0, 0)])


def test_axis_angle_quat_known_values():
    np.testing.assert_allclose(axis_angle_quat((0, 2, 0), 180), [0, 1, 0, 0], atol=1e-12)
    s = np.sqrt(0.5)
    np.testing.assert_allclose(axis_angle_quat((1, 0, 0), 90), [s, 0, 0, s])


@pytest.mark.slow
def test_scripted_transfer_cube_succeeds_on_20_episodes(tmp_path, gl_ok):
    from geomola.sim.recorder import record

    t0 = time.perf_counter()
    summary = record(tmp_path, task="transfer-cube", episodes=20, seed=1000, height=120, width=160)
    seconds = time.perf_counter() - t0
    print(f"transfer-cube: {summary.success_rate:.0%} of 20 in {seconds:.1f} s ({seconds / 20:.2f} s/episode)")
    assert summary.success_rate >= 0.9
    assert len(summary.written) == sum(r.success for r in summary.results)


@pytest.mark.slow
def test_scripted_insertion_mostly_succeeds():
    from geomola.sim.aloha_env import AlohaSimEnv
    from geomola.sim.scripted import scripted_policy

    env = AlohaSimEnv("insertion", render=False)
    best = []
    for seed in range(500, 510):
        env.reset(seed)
        policy = scripted_policy(env)
        best.append(max(env.step(policy.act(t)) for t in range(policy.episode_steps)))
    assert np.mean(np.array(best) == 4) >= 0.8, best
