"""Closed-loop rollout mechanics: known-answer stand-in policies, target planning, observations, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("mujoco", reason="mujoco is not installed (pip install 'geomola[sim]')")
pytest.importorskip("gym_aloha", reason="gym-aloha is not installed (pip install 'geomola[sim]')")

from geomola.errors import ConfigError, InputError  # noqa: E402
from geomola.sim.rollout import (  # noqa: E402
    Execution,
    as_targets,
    execute,
    interpolate,
    observe,
    plan_targets,
    rollout,
    run_episode,
    segment_steps,
    settled,
)
from geomola.sim.scripted import TransferCubePolicy, axis_angle_quat  # noqa: E402

pytestmark = pytest.mark.sim
SIZE = dict(height=96, width=128)


class ScriptedKeyposes:
    """Stand-in policy: the scripted transfer-cube plan replayed as keyposes, one per act() call.

    The keyposes are both arms' targets at every waypoint time of either arm, so executing them
    one after the other retraces the scripted paths (only the timing changes).
    """

    def __init__(self, env) -> None:
        self.env = env
        self.calls: list[dict] = []

    def reset(self) -> None:
        """Plan from the freshly reset scene."""
        plan = TransferCubePolicy(self.env)
        times = sorted({w.t for w in plan.left.waypoints} | {w.t for w in plan.right.waypoints})[1:]
        self.keys = [np.stack([plan.left(t), plan.right(t)]) for t in times]
        self.calls = []

    def act(self, observation: dict) -> np.ndarray:
        """The next scripted keypose (2, 8); the last one is repeated."""
        self.calls.append(observation)
        return self.keys[min(len(self.calls) - 1, len(self.keys) - 1)]


# the scripted stand-in gives mocap commands, not measured poses: no waiting for arrival at them
AS_COMMANDED = Execution(settle_max_steps=0)


class DoNothing:
    """Stand-in policy that asks to stay where the arms are."""

    def act(self, observation: dict) -> np.ndarray:
        """The current end-effector state as the next keypose."""
        return observation["ee_state"]


def _pose(xyz, deg, g):
    return np.concatenate([xyz, axis_angle_quat((0, 0, 1), deg), [g]])


def test_interpolate_known_values():
    a = np.stack([_pose([0, 0, 0], 0, 0.0), _pose([1, 1, 1], 0, 1.0)])
    b = np.stack([_pose([0.4, 0, 0], 90, 1.0), _pose([1, 1, 1], 0, 1.0)])
    out = interpolate(a, b, 4)
    assert out.shape == (4, 2, 8)
    np.testing.assert_allclose(out[:, 0, 0], [0.1, 0.2, 0.3, 0.4])
    np.testing.assert_allclose(out[:, 0, 7], [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(out[1, 0, 3:7], axis_angle_quat((0, 0, 1), 45), atol=1e-12)
    np.testing.assert_allclose(out[:, 1], np.repeat(b[1:2], 4, axis=0))  # the arm at rest stays put
    np.testing.assert_allclose(out[-1], b)


def test_segment_steps_follow_the_tightest_limit():
    t = Execution(max_step_m=0.01, max_step_deg=3.0, max_step_gripper=0.1, min_steps=1)
    a = np.stack([_pose([0, 0, 0], 0, 0.0)] * 2)
    assert segment_steps(a, a, t) == 1
    b = a.copy()
    b[1, 0] = 0.25  # 25 cm: 25 steps
    assert segment_steps(a, b, t) == 25
    b[0, 3:7] = axis_angle_quat((0, 0, 1), 90)  # 90 degrees: 30 steps
    assert segment_steps(a, b, t) == 30
    b[0, 7] = 1.0  # gripper 0 -> 1: 10 steps, not the tightest
    assert segment_steps(a, b, t) == 30


def test_plan_targets_chains_skips_the_start_and_holds():
    t = Execution(max_step_m=0.1, max_step_deg=90.0, max_step_gripper=1.0, min_steps=8)
    cur = np.stack([_pose([0, 0, 0], 0, 1.0)] * 2)
    wp1, wp2 = cur.copy(), cur.copy()
    wp1[:, 0] = 0.2
    wp2[:, 0] = 0.5
    plan = plan_targets(cur, np.stack([cur, wp1, wp2]), t)  # a trajectory starting at the current target
    assert len(plan) == 8  # 2 + 3 steps of motion, then held up to min_steps
    np.testing.assert_allclose(plan[:5, 0, 0], [0.1, 0.2, 0.3, 0.4, 0.5])
    np.testing.assert_allclose(plan[5:], np.repeat(wp2[None], 3, axis=0))
    assert len(plan_targets(cur, cur[None], t)) == 8  # "stay": a hold of min_steps


def test_the_gripper_acts_at_the_reached_pose_not_on_the_way():
    t = Execution(max_step_m=0.1, max_step_deg=90.0, max_step_gripper=0.5, min_steps=1)
    cur = np.stack([_pose([0, 0, 0.3], 0, 1.0)] * 2)  # both open
    grasp = cur.copy()
    grasp[:, 2] = 0.0  # 30 cm down: 3 steps
    grasp[1, 7] = 0.0  # and close the second gripper: 2 more steps, at the bottom
    plan = plan_targets(cur, grasp[None], t)
    assert len(plan) == 5
    np.testing.assert_allclose(plan[:3, :, 2], [[0.2, 0.2], [0.1, 0.1], [0.0, 0.0]], atol=1e-12)
    np.testing.assert_array_equal(plan[:3, :, 7], np.ones((3, 2)))  # still open while descending
    np.testing.assert_allclose(plan[3:, 1, 7], [0.5, 0.0])
    np.testing.assert_allclose(plan[3:, :, :7], np.repeat(grasp[None, :, :7], 2, axis=0))


def test_gripper_commands_are_thresholded():
    targets = np.zeros((3, 2, 8))
    targets[:, :, 7] = [[0.1, 0.49], [0.51, 0.81], [0.5, 1.0]]
    cmd = Execution().commands(targets)
    np.testing.assert_array_equal(cmd[..., 7], [[0, 0], [1, 1], [0, 1]])  # open: a probability above 0.5
    np.testing.assert_array_equal(Execution(gripper_threshold=None).commands(targets), targets)
    assert targets[1, 0, 7] == 0.51  # the input is left alone


def test_as_targets_accepts_arrays_and_dicts():
    torch = pytest.importorskip("torch")
    key = np.stack([_pose([0.1, 0.2, 0.3], 30, 0.7)] * 2)
    np.testing.assert_allclose(as_targets(key), key[None])
    traj = np.stack([key] * 5)
    assert as_targets(traj[None]).shape == (5, 2, 8)  # a batch axis of 1 is dropped
    d = {
        "position": torch.tensor(traj[None, ..., :3]),
        "rotation": torch.tensor(2 * traj[None, ..., 3:7]),
        "gripper": torch.tensor(traj[None, ..., 7]),
    }
    np.testing.assert_allclose(as_targets(d), traj, atol=1e-12)  # quaternions normalised
    with pytest.raises(InputError, match="expected"):
        as_targets(np.zeros((2, 7)))
    bad = key.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        as_targets(bad)


def test_settled_means_every_arm_within_the_tolerance():
    goal = np.array([[0.1, 0.5, 0.2, 0, 0, 0, 1, 1.0], [-0.1, 0.5, 0.3, 0, 0, 0, 1, 0.0]])
    measured = goal.copy()
    measured[:, 3:] = 0.5  # orientation and gripper do not count
    measured[0, :3] += [0.006, 0.0, -0.0079]  # 9.9 mm
    assert settled(goal, measured)
    measured[1, 2] += 0.0101  # the right arm 10.1 mm off
    assert not settled(goal, measured)
    assert settled(goal, measured, Execution(settle_tolerance_m=0.011))
    with pytest.raises(ConfigError):
        Execution(settle_max_steps=-1)


@pytest.fixture(scope="module")
def env(gl_ok):
    from geomola.sim.aloha_env import AlohaSimEnv

    with AlohaSimEnv("transfer-cube", **SIZE) as e:
        yield e


def test_observation_is_a_dataset_frame(env):
    env.reset(3)
    obs = observe(env, "hand it over")
    cam = env.camera
    assert obs["rgb"][cam].shape == (96, 128, 3) and obs["rgb"][cam].dtype == np.uint8
    pm = obs["pointmap"][cam]
    assert pm.shape == (96, 128, 3) and pm.dtype == np.float32
    assert obs["ee_state"].shape == (2, 8) and obs["instruction"] == "hand it over"
    np.testing.assert_allclose(obs["extrinsics"][cam], env.camera_to_world(), atol=1e-6)
    # the table (z = 0) fills most valid pixels; the cube's top face is its full height above it
    z = pm[..., 2][np.isfinite(pm[..., 2])]
    assert np.median(z) == pytest.approx(0.0, abs=2e-3)
    cube = env.object_pose("red_box_joint")[:3]
    near = np.linalg.norm(pm[..., :2] - cube[:2], axis=-1) < 0.008
    top = 2 * env.geom_half_size("red_box")[2]
    assert np.nanmax(pm[near][:, 2]) == pytest.approx(top, abs=0.01)


def test_observed_gripper_is_the_binary_command_like_the_dataset(env):
    env.reset(3)
    target = env.mocap_target()
    target[:, 7] = [0.7, 0.3]  # right arm commanded mostly open, left mostly closed
    env.step(target)
    obs = observe(env, "hand it over")
    np.testing.assert_array_equal(obs["ee_state"][:, 7], [1.0, 0.0])
    np.testing.assert_array_equal(obs["gripper"], [1.0, 0.0])


def test_scripted_keyposes_reach_success_and_stay_in_the_loop(env):
    policy = ScriptedKeyposes(env)
    out = run_episode(env, policy, seed=100_000, max_steps=400, execution=AS_COMMANDED)
    assert out.success and out.max_reward == 4
    assert out.policy_calls == len(policy.calls) >= 5  # one observation per keypose
    assert out.steps < 400  # stops at success
    steps = [o["step"] for o in policy.calls]
    assert steps == sorted(steps) and steps[0] == 0


def test_execute_waits_until_the_measured_tools_arrive(env):
    errors, steps = {}, {}
    for wait in (0, 40):
        env.reset(5)
        goal = env.ee_state().astype(np.float64)
        goal[:, :3] += [[0.05, 0.0, -0.08], [-0.05, 0.02, -0.08]]  # both tools 8 cm down, sideways
        rewards: list[int] = []

        def keep(reward: int) -> bool:
            rewards.append(reward)
            return False  # never stop early

        execute(env, env.mocap_target(), goal[None], Execution(settle_max_steps=wait), keep)
        errors[wait] = np.linalg.norm(env.ee_state()[:, :3] - goal[:, :3], axis=-1).max()
        steps[wait] = len(rewards)
    # measured: 5.1 cm behind after the 23-step move; the 40-step wait is used up and halves it
    assert steps[0] == 23 and errors[0] > 0.04, (steps, errors)
    assert steps[40] == 63 and errors[40] < 0.6 * errors[0], (steps, errors)


def test_doing_nothing_scores_zero(env):
    out = run_episode(env, DoNothing(), seed=100_001, max_steps=120, execution=AS_COMMANDED)
    assert out.max_reward == 0 and not out.success
    assert out.steps == 120 and out.policy_calls == 120 // Execution().min_steps


def test_rollout_summary_json_and_video(tmp_path, env):
    summary = rollout(
        ScriptedKeyposes(env),
        episodes=2,
        seed=7,
        max_steps=300,
        video_dir=tmp_path / "v",
        video_format="gif",
        env=env,
        execution=AS_COMMANDED,
    )
    assert summary.success_rate == 1.0 and summary.stages == {0: 0, 1: 0, 2: 0, 3: 0, 4: 2}
    d = json.loads(summary.save(tmp_path / "r.json").read_text())
    assert d["success_rate"] == 1.0 and d["stages"]["4"] == 2 and len(d["per_episode"]) == 2
    assert d["stage_at_least"]["2"] == 1.0
    videos = sorted((tmp_path / "v").glob("*.gif"))
    assert [v.name for v in videos] == ["episode_000_seed7.gif", "episode_001_seed8.gif"]
    import imageio.v2 as imageio

    frames = imageio.mimread(videos[0])
    assert len(frames) > 10 and frames[0].shape[:2] == (96, 128)


def test_cli_names_a_missing_policy_folder(tmp_path):
    from typer.testing import CliRunner

    from geomola.cli.app import app

    r = CliRunner().invoke(app, ["rollout", "aloha-sim", "--policy", str(tmp_path / "nope"), "--episodes", "1"])
    assert r.exit_code != 0
    assert "nope" in str(r.exception) and "no such policy run folder" in str(r.exception)
