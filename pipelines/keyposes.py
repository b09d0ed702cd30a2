"""Keypose heuristics shared by the converters, each recorded by name and parameters."""

from __future__ import annotations

import numpy as np


def peract_keyposes(
    gripper_open: np.ndarray, joint_velocities: np.ndarray, stop_delta: float = 0.1, stop_buffer: int = 4
) -> list[int]:
    """PerAct's heuristic: gripper changes, arm stops (with a refractory buffer) and the last frame.

    Indices i-1, i-2 wrap around at the start exactly as PerAct's list indexing does, so the
    result matches the keyposes every RLBench policy (PerAct, RVT, 3D Diffuser Actor) trains on.
    """
    g = np.asarray(gripper_open, dtype=np.float64).reshape(-1)
    vel = np.asarray(joint_velocities, dtype=np.float64)
    n = len(g)
    small = np.all(np.abs(vel.reshape(n, -1)) <= stop_delta, axis=1)
    keyposes: list[int] = []
    buffer = 0
    for i in range(n):
        steady = i < n - 2 and g[i] == g[i + 1] and g[i] == g[i - 1] and g[i - 2] == g[i - 1]
        stopped = buffer <= 0 and small[i] and i != n - 2 and steady
        buffer = stop_buffer if stopped else buffer - 1
        if i > 0 and (g[i] != g[i - 1] or i == n - 1 or stopped):
            keyposes.append(i)
    if len(keyposes) > 1 and keyposes[-1] - 1 == keyposes[-2]:
        keyposes.pop(-2)
    return keyposes


def gripper_change_keyposes(gripper: np.ndarray) -> np.ndarray:
    """Frames whose (thresholded) gripper state differs from the previous frame, per arm unioned."""
    g = np.asarray(gripper, dtype=np.float64)
    g = g.reshape(len(g), -1) > 0.5
    changed = np.any(g[1:] != g[:-1], axis=1)
    return np.flatnonzero(changed) + 1


def dda_calvin_keyposes(
    positions: np.ndarray, gripper: np.ndarray, top_fraction: float = 0.2, min_gap: int = 5
) -> list[int]:
    """3D Diffuser Actor's CALVIN heuristic: sharp accelerations, gripper changes, the last frame.

    Velocity is the per-frame position difference (zero at frame 0); acceleration at t is the
    norm of velocity(t+1) - velocity(t) (zero at the last frame). Keyposes are the strict local
    maxima of acceleration at or above the top `top_fraction` quantile, thinned left to right to
    at least `min_gap` frames apart, plus every frame whose gripper value differs from the
    previous frame, the frame before each such change (when it is past frame 0) and the last frame.
    """
    p = np.asarray(positions, dtype=np.float64).reshape(len(positions), -1)
    g = np.asarray(gripper, dtype=np.float64).reshape(len(p), -1)
    n = len(p)
    if n == 0:
        return []
    vel = np.diff(p, axis=0, prepend=p[:1])
    acc = np.zeros(n)
    acc[:-1] = np.linalg.norm(vel[1:] - vel[:-1], axis=1)
    inner = np.arange(1, n - 1)
    maxima = inner[(acc[inner] > acc[inner - 1]) & (acc[inner] > acc[inner + 1])]
    cut = np.sort(acc)[::-1][min(int(n * top_fraction), n - 1)]
    thinned: list[int] = []
    for i in maxima[acc[maxima] >= cut]:
        if not thinned or i - thinned[-1] >= min_gap:
            thinned.append(int(i))
    changes = (np.flatnonzero(np.any(g[1:] != g[:-1], axis=1)) + 1).tolist()
    before = [c - 1 for c in changes if c > 1]
    return sorted(set(thinned) | set(changes) | set(before) | {n - 1})


def gripper_stop_keyposes(
    gripper: np.ndarray, joint_velocities: np.ndarray, stop_delta: float = 0.1, threshold: float = 0.5, min_gap: int = 5
) -> list[int]:
    """Union over arms of gripper changes and arm stops, plus the last frame.

    gripper (T, n_arms) is thresholded at `threshold`; a change is a frame whose state differs
    from the previous one. joint_velocities (T, n_arms, D): an arm stops at the first frame of a
    run in which all its |velocities| <= stop_delta (runs starting at frame 0 are the initial
    rest, not a stop). Stops closer than `min_gap` frames to a gripper change, the last frame or
    an earlier kept stop are dropped; gripper changes and the last frame are always kept.
    """
    g = np.asarray(gripper, dtype=np.float64)
    n = len(g)
    if n == 0:
        return []
    g = g.reshape(n, -1) > threshold
    v = np.abs(np.asarray(joint_velocities, dtype=np.float64)).reshape(n, g.shape[1], -1)
    small = np.all(v <= stop_delta, axis=2)  # (T, n_arms)
    forced = set((np.flatnonzero(np.any(g[1:] != g[:-1], axis=1)) + 1).tolist()) | {n - 1}
    onsets = sorted(set((np.flatnonzero(np.any(small[1:] & ~small[:-1], axis=1)) + 1).tolist()))
    stops: list[int] = []
    for s in onsets:
        if min(abs(s - f) for f in forced) >= min_gap and (not stops or s - stops[-1] >= min_gap):
            stops.append(s)
    return sorted(forced | set(stops))
