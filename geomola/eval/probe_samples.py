"""The code probe's samples from a dataset: observed frame -> next keypose, with the codes and a raw observation.

Samples are the policy's keypose pairs (`keypose_pairs`; dense_stride 1: every frame before the
episode's last keypose observes the next keypose). The raw observation of a frame is its
proprioception plus a coarse, cheap summary of what the cameras see:
- ee_state at t per arm: xyz (m), quaternion xyzw (sign fixed to w >= 0), gripper (1 open);
- per camera, a GRID x GRID grid of cell means: RGB in [0, 1] and the valid pointmap XYZ (m), NaN
  where a cell holds no valid point (the probe fills those with the training mean).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from geomola.data.dataset import Dataset
from geomola.data.keypose_samples import keypose_pairs
from geomola.eval.code_probe import gripper_change_classes
from geomola.geometry.rotations import quat_canonical

GRID = 4
OBSERVATION_DEFINITION = (
    "ee_state at t (per arm xyz, quaternion xyzw with w >= 0, gripper) and, per camera, "
    f"the {GRID}x{GRID} grid of cell means of RGB (0..1) and of the valid pointmap xyz (m)"
)


@dataclass
class ProbeSamples:
    """Keypose samples of a set of episodes, in episode order; leading axis N."""

    episodes: np.ndarray  # (N,) episode index
    frames: np.ndarray  # (N,) observed frame t
    targets: np.ndarray  # (N,) next keypose frame
    codes: np.ndarray  # (N, n_s) codes at t
    displacement: np.ndarray  # (N, A, 3) m, target position - current position
    gripper: np.ndarray  # (N, A) class index of code_probe.GRIPPER_CLASSES
    observation: np.ndarray  # (N, D) raw observation features


def grid_means(values: np.ndarray, grid: int = GRID) -> np.ndarray:
    """Cell means (T, grid * grid, C) of images (T, H, W, C) over a grid x grid partition, NaN entries
    left out (NaN where a cell has no finite value); cells split H and W as evenly as integers allow."""
    t, h, w, c = values.shape
    rows, cols = (np.arange(h) * grid) // h, (np.arange(w) * grid) // w
    cell = (rows[:, None] * grid + cols[None, :]).ravel()
    member = np.eye(grid * grid)[cell]  # (H * W, G * G)
    flat = values.reshape(t, h * w, c).astype(np.float64)
    finite = np.isfinite(flat)
    sums = np.einsum("tpc,pg->tgc", np.where(finite, flat, 0.0), member)
    counts = np.einsum("tpc,pg->tgc", finite.astype(np.float64), member)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / counts, np.nan)


def observation_features(
    ee_state: np.ndarray, rgbs: Sequence[np.ndarray], pointmaps: Sequence[np.ndarray]
) -> np.ndarray:
    """Raw observation features (T, D) of frames: ee_state (T, A, 8) and per camera RGB uint8 and
    pointmaps (T, H, W, 3)."""
    state = np.asarray(ee_state, np.float64).copy()
    state[..., 3:7] = quat_canonical(state[..., 3:7])
    parts = [state.reshape(len(state), -1)]
    for rgb, pm in zip(rgbs, pointmaps):
        parts.append(grid_means(np.asarray(rgb, np.float64) / 255.0).reshape(len(state), -1))
        parts.append(grid_means(np.asarray(pm, np.float64)).reshape(len(state), -1))
    return np.concatenate(parts, axis=1)


def code_features(codes: np.ndarray, num_codes: int) -> np.ndarray:
    """One-hot (N, n_s * K) of each code position: the codes alone, no order among code indices."""
    codes = np.asarray(codes, np.int64)
    return np.eye(num_codes)[codes].reshape(len(codes), -1)


def probe_samples(
    ds: Dataset, episodes: Sequence[int], codes: Mapping[int, np.ndarray], dense_stride: int = 1
) -> ProbeSamples | None:
    """Every keypose sample of `episodes` with its codes (`codes[e]` (L, n_s) per episode), targets and
    raw observation (None when no episode has a keypose after frame 0)."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ProbeSamples.__dataclass_fields__}
    for e in episodes:
        rec = ds.episodes[e]
        pairs = keypose_pairs(rec.keyposes, rec.length, dense_stride)
        if not pairs:
            continue
        frames, targets = (np.array(v, np.int64) for v in zip(*pairs))
        ep = ds.episode(e)
        state = np.asarray(ep["ee_state"], np.float64)
        cams = ds.camera_names
        obs = observation_features(
            state[frames], [ep.rgb(c, frames) for c in cams], [ep.pointmap(c, frames) for c in cams]
        )
        cols["episodes"].append(np.full(len(frames), e, np.int64))
        cols["frames"].append(frames)
        cols["targets"].append(targets)
        cols["codes"].append(np.asarray(codes[e])[frames])
        cols["displacement"].append(state[targets, :, :3] - state[frames, :, :3])
        cols["gripper"].append(gripper_change_classes(state[frames, :, 7], state[targets, :, 7]))
        cols["observation"].append(obs)
    if not cols["episodes"]:
        return None
    return ProbeSamples(**{k: np.concatenate(v) for k, v in cols.items()})
