"""What `Policy.act` refuses before it runs the model: an observation it cannot act on sensibly.

A NaN or Inf in the end-effector state flows through the diffusion into a NaN action, and a
scene without one valid 3D point leaves the policy blind while it still answers; a robot must not
receive either. So each is one clear InputError naming the field.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from geomola.errors import InputError

STATE_DIM = 8  # xyz, quaternion xyzw, gripper (1 open)


def camera_array(obs: Mapping[str, Any], cam: str, field: str) -> np.ndarray:
    """obs[field][cam] or obs[f"{cam}/{field}"] (a dataset frame's naming), without a frame axis."""
    if isinstance(obs.get(field), Mapping) and cam in obs[field]:
        arr = obs[field][cam]
    elif f"{cam}/{field}" in obs:
        arr = obs[f"{cam}/{field}"]
    else:
        raise InputError(
            None, f"observation has no {field} of camera {cam!r} (give obs[{field!r}][{cam!r}] or obs['{cam}/{field}'])"
        )
    arr = np.asarray(arr)
    return arr[0] if arr.ndim == 4 else arr


def _state(obs: Mapping[str, Any], n_arms: int) -> np.ndarray:
    """obs["ee_state"] as (n_arms, 8) float32, refusing other types, shapes and non-finite values."""
    if "ee_state" not in obs:
        raise InputError(None, f"observation has no 'ee_state' ({n_arms}, {STATE_DIM})")
    raw = obs["ee_state"]
    try:
        given = np.asarray(raw.detach().cpu().numpy() if hasattr(raw, "detach") else raw)
    except (TypeError, ValueError) as exc:  # ragged lists
        raise InputError(None, f"ee_state is not an array of numbers ({exc})") from None
    if given.dtype.kind not in "iuf":
        raise InputError(None, f"ee_state must hold numbers, got {given.dtype} ({type(raw).__name__})")
    if given.shape not in ((n_arms, STATE_DIM), (1, n_arms, STATE_DIM)) + (((STATE_DIM,),) if n_arms == 1 else ()):
        raise InputError(
            None,
            f"ee_state has shape {given.shape}, the policy drives {n_arms} arm(s): give "
            f"({n_arms}, {STATE_DIM}) = xyz, quaternion xyzw, gripper per arm",
        )
    state = given.astype(np.float32).reshape(n_arms, STATE_DIM)
    bad = np.flatnonzero(~np.isfinite(state).all(axis=1))
    if bad.size:
        raise InputError(None, f"ee_state of arm {int(bad[0])} holds NaN or Inf: {state[bad[0]].tolist()}")
    zero = np.flatnonzero(np.linalg.norm(state[:, 3:7], axis=1) < 1e-6)
    if zero.size:
        raise InputError(None, f"ee_state of arm {int(zero[0])}: the quaternion xyzw is zero, not a rotation")
    return state


def check_observation(obs: Mapping[str, Any], n_arms: int, cameras: list[str]) -> np.ndarray:
    """The (n_arms, 8) end-effector state of an observation `Policy.act` can act on; InputError otherwise.

    Refused: a missing, non-numeric, wrongly shaped or non-finite `ee_state` (or a zero quaternion),
    and cameras whose pointmaps hold no valid (finite) point at all.
    """
    if not isinstance(obs, Mapping):
        raise InputError(None, f"observation must be a mapping (dict), got {type(obs).__name__}")
    state = _state(obs, n_arms)
    valid = 0
    for cam in cameras:
        pm = camera_array(obs, cam, "pointmap")
        if pm.dtype.kind not in "iuf" or pm.ndim != 3 or pm.shape[-1] != 3:
            raise InputError(
                None, f"camera {cam!r}: pointmap must be numbers of shape (H, W, 3), got {pm.dtype} {pm.shape}"
            )
        valid += int(np.isfinite(pm).all(axis=-1).sum())
    if cameras and valid == 0:
        raise InputError(
            None,
            f"no valid scene point: every pointmap pixel of camera(s) {cameras} is NaN or Inf "
            "(is the depth sensor running?)",
        )
    return state
