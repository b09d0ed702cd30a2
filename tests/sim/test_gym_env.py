"""The gymnasium environments geomola/Aloha*-v0 and the select_action adapter."""

from __future__ import annotations

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium", reason="gymnasium is not installed (pip install 'geomola[ecosystem]')")
pytest.importorskip("gym_aloha", reason="gym-aloha is not installed (pip install 'geomola[sim]')")

import geomola.sim.gym_env  # noqa: F401  (registers the ids)
from geomola.sim.aloha_env import AlohaSimEnv
from geomola.sim.gym_policy import SelectActionPolicy
from geomola.sim.rollout import Execution, observe, plan_targets
from geomola.sim.scripted import scripted_policy

SMALL = {"height": 48, "width": 64}


@pytest.fixture
def env(gl_ok):
    e = gymnasium.make("geomola/AlohaTransferCube-v0", **SMALL)
    yield e
    e.close()


def test_ids_spaces_and_limits(env, gl_ok):
    assert env.spec.max_episode_steps == 600
    assert env.action_space.shape == (2, 8) and env.action_space.dtype == np.float32
    space = env.observation_space
    assert space["rgb"]["top"].shape == (48, 64, 3) and space["pointmap"]["top"].shape == (48, 64, 3)
    assert space["ee_state"].shape == (2, 8) and space["joints"].shape == (14,)
    obs, info = env.reset(seed=7)
    assert obs in space and info["instruction"].startswith("pick up the red cube")
    assert np.isnan(obs["pointmap"]["top"]).any()  # NaN where nothing is hit, as in a converted dataset
    other = gymnasium.make("geomola/AlohaInsertion-v0", **SMALL)
    try:
        assert other.unwrapped.sim.spec.name == "insertion"
    finally:
        other.close()


def test_steps_are_the_sim_steps(env, gl_ok):
    """Same seed, same targets: the gym env's observations are AlohaSimEnv's own."""
    obs, _ = env.reset(seed=3)
    sim = AlohaSimEnv(task="transfer-cube", **SMALL)
    try:
        sim.reset(3)
        np.testing.assert_array_equal(obs["rgb"]["top"], observe(sim, "")["rgb"]["top"])
        script = scripted_policy(sim)
        for t in range(5):
            target = script.act(t)
            obs, reward, terminated, truncated, info = env.step(target)
            sim.step(target)
        mine = observe(sim, "")
        np.testing.assert_array_equal(obs["ee_state"], mine["ee_state"])
        np.testing.assert_array_equal(obs["pointmap"]["top"], mine["pointmap"]["top"])
        assert (reward, terminated, truncated, info["step"]) == (0.0, False, False, 5)
    finally:
        sim.close()


def test_reset_is_seeded(env, gl_ok):
    a, _ = env.reset(seed=11)
    b, _ = env.reset(seed=11)
    c, _ = env.reset(seed=12)
    np.testing.assert_array_equal(a["pointmap"]["top"], b["pointmap"]["top"])
    assert not np.array_equal(a["rgb"]["top"], c["rgb"]["top"])


def test_scripted_demo_succeeds_through_the_gym_api(env, gl_ok):
    env.reset(seed=0)
    script = scripted_policy(env.unwrapped.sim)
    for t in range(script.episode_steps):
        _, reward, terminated, _, info = env.step(script.act(t))
        if terminated:
            break
    assert terminated and reward == 4.0 and info["is_success"]


class _OneKeypose:
    """A policy predicting a fixed keypose: 5 cm above where the tools are at the first call."""

    def __init__(self):
        self.calls, self.goal = 0, None

    def reset(self):
        self.calls, self.goal = 0, None

    def act(self, obs):
        self.calls += 1
        if self.goal is None:
            self.goal = np.array(obs["ee_state"], np.float64)
            self.goal[:, 2] += 0.05
        return self.goal


def test_select_action_plans_like_the_rollout(env, gl_ok):
    policy = _OneKeypose()
    adapter = SelectActionPolicy(policy, Execution())
    obs, _ = env.reset(seed=5)
    adapter.reset()
    start = np.array(obs["ee_state"], np.float64)
    expected = plan_targets(start, Execution().commands(start[None] + [0, 0, 0.05, 0, 0, 0, 0, 0]), Execution())
    actions = []
    for _ in range(len(expected)):
        actions.append(adapter.select_action(obs))
        obs, *_ = env.step(actions[-1])
    np.testing.assert_allclose(np.stack(actions), expected, atol=1e-6)
    assert policy.calls == 1
    adapter.select_action(obs)  # the queue is spent: a new prediction
    assert policy.calls == 2
    adapter.reset()
    assert policy.calls == 0 and adapter.calls == 0
