"""Keypose heuristics shared by the converters, each recorded by name and parameters."""

from __future__ import annotations

import numpy as np


def peract_keyposes(gripper_open: np.ndarray, joint_velocities: np.ndarray, stop_delta: float = 0.1, stop_buffer: int = 4) -> list[int]:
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
