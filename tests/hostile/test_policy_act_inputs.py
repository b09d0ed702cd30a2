"""Hostile observations for `Policy.act`: each is one clear InputError, never a NaN action or a raw exception.

Kind of each case (issue 13): a NaN/Inf state and a scene without a valid point were "silent
wrong result" (a NaN action, or an action from no scene at all); an ee_state of the wrong
length or type was "traceback" (numpy's ValueError) or, when its size happened to be a multiple
of 8, "silent wrong result" (reshaped into other arms).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from geomola.errors import InputError
from geomola.eval.policy_api import Policy
from geomola.models.policy import Policy3D
from geomola.models.policy_presets import preset

SIZE = 16


def make_policy(n_arms: int = 1) -> Policy:
    """A randomly initialised tiny no-latents policy on one camera (checks come before the model runs)."""
    torch.manual_seed(0)
    model = Policy3D(
        preset(
            "tiny",
            workspace_lo=[-0.5, -0.5, 0.0],
            workspace_hi=[0.5, 0.5, 1.0],
            no_latents=True,
            image_size=SIZE,
            n_arms=n_arms,
        )
    )
    cfg = SimpleNamespace(
        options=SimpleNamespace(eval_sampler="ddim", eval_steps=2), model=SimpleNamespace(cameras=["front"])
    )
    return Policy(model, cfg)


def observation(n_arms: int = 1, **over) -> dict:
    """A sound observation: a plane 0.5 m below the camera, arms at rest with identity rotation, gripper open."""
    ys, xs = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32) / SIZE - 0.5
    pm = np.stack([xs, ys, np.full_like(xs, 0.3)], -1)
    state = np.tile(np.array([0.0, 0.0, 0.5, 0, 0, 0, 1, 1], np.float32), (n_arms, 1))
    obs = {
        "rgb": {"front": np.full((SIZE, SIZE, 3), 128, np.uint8)},
        "pointmap": {"front": pm},
        "ee_state": state,
        "instruction": "open the drawer",
    }
    obs.update(over)
    return obs


@pytest.fixture(scope="module")
def policy():
    return make_policy()


def test_sound_observation_gives_a_finite_action(policy):
    out = policy.act(observation())
    assert out["position"].shape == (1, 1, 3) and all(np.isfinite(v).all() for v in out.values())


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_state_is_refused(policy, value):
    """Silent wrong result: a NaN state gave a NaN action."""
    state = observation()["ee_state"].copy()
    state[0, 1] = value
    with pytest.raises(InputError, match=r"ee_state of arm 0 holds NaN or Inf"):
        policy.act(observation(ee_state=state))


def test_zero_quaternion_is_refused(policy):
    """Silent wrong result: a zero quaternion is no rotation but was fed to the model."""
    state = observation()["ee_state"].copy()
    state[0, 3:7] = 0
    with pytest.raises(InputError, match=r"arm 0: the quaternion xyzw is zero"):
        policy.act(observation(ee_state=state))


@pytest.mark.parametrize("pointmap", ["all_nan", "all_inf", "nan_in_one_coordinate"])
def test_scene_without_a_valid_point_is_refused(policy, pointmap):
    """Silent wrong result: with every pixel invalid the policy still answered, from no scene at all."""
    pm = observation()["pointmap"]["front"].copy()
    if pointmap == "all_nan":
        pm[:] = np.nan
    elif pointmap == "all_inf":
        pm[:] = np.inf
    else:
        pm[..., 2] = np.nan  # x, y finite but no pixel is a full point
    with pytest.raises(InputError, match=r"no valid scene point: every pointmap pixel of camera\(s\) \['front'\]"):
        policy.act(observation(pointmap={"front": pm}))


def test_one_valid_point_is_enough(policy):
    pm = np.full((SIZE, SIZE, 3), np.nan, np.float32)
    pm[3, 4] = (0.1, 0.0, 0.3)
    assert np.isfinite(policy.act(observation(pointmap={"front": pm}))["position"]).all()


@pytest.mark.parametrize(
    "state", [np.zeros(7), np.zeros(9), np.zeros((2, 8)), np.zeros(16), np.zeros((4, 4)), np.zeros((1, 1, 1, 8)), []]
)
def test_state_of_the_wrong_length_is_refused(policy, state):
    """Traceback (numpy's "cannot reshape") or, for 16 values, a silent second arm."""
    with pytest.raises(InputError, match=r"ee_state has shape .* the policy drives 1 arm\(s\): give \(1, 8\)"):
        policy.act(observation(ee_state=state))


@pytest.mark.parametrize(
    "state",
    ["0 0 0.5 0 0 0 1 1", None, [[0.0] * 8, [0.0] * 3], {"x": 1}, np.array(["a"] * 8), [True] * 8, [object()] * 8],
)
def test_state_of_the_wrong_type_is_refused(policy, state):
    """Traceback: numpy's ValueError / TypeError on a string, None, a ragged list or a dict."""
    with pytest.raises(InputError, match=r"ee_state (must hold numbers|is not an array of numbers)"):
        policy.act(observation(ee_state=state))


def test_missing_state_and_non_mapping_observation_are_refused(policy):
    obs = observation()
    del obs["ee_state"]
    with pytest.raises(InputError, match=r"observation has no 'ee_state' \(1, 8\)"):
        policy.act(obs)
    with pytest.raises(InputError, match=r"observation must be a mapping"):
        policy.act([1, 2, 3])


def test_state_forms_that_are_accepted_act_alike():
    """(8,), (1, 8), (1, 1, 8), a list or a tensor: the same action from the same generator seed."""
    base = observation()["ee_state"]
    actions = []
    for form in (base[0], base, base[None], base.tolist(), torch.from_numpy(base)):
        actions.append(make_policy().act(observation(ee_state=form))["position"])
    assert all(np.array_equal(a, actions[0]) for a in actions)


def test_two_arm_policy_takes_two_rows():
    two = make_policy(n_arms=2)
    assert two.act(observation(n_arms=2))["position"].shape == (1, 2, 3)
    with pytest.raises(InputError, match=r"ee_state has shape \(8,\), the policy drives 2 arm\(s\)"):
        two.act(observation(ee_state=np.zeros(8)))
