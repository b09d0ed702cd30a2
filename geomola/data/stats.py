"""Dataset statistics computed at conversion: moments, true quantiles and workspace bounds."""

from __future__ import annotations

import numpy as np

from geomola.schemas.models import ArrayStats, Bounds, Statistics

QUANTILES = (0.01, 0.05, 0.5, 0.95, 0.99)
SCENE_QUANTILES = (0.01, 0.99)


def array_stats(values: np.ndarray) -> ArrayStats:
    """Per-channel statistics of `values` (frames first; trailing dims flattened into channels)."""
    flat = np.asarray(values, dtype=np.float64).reshape(values.shape[0], -1)
    if flat.shape[0] == 0:
        zeros = [0.0] * flat.shape[1]
        return ArrayStats(
            count=0, mean=zeros, std=zeros, min=zeros, max=zeros, q01=zeros, q05=zeros, q50=zeros, q95=zeros, q99=zeros
        )
    q = np.quantile(flat, QUANTILES, axis=0)
    return ArrayStats(
        count=int(flat.shape[0]),
        mean=flat.mean(0).tolist(),
        std=flat.std(0).tolist(),
        min=flat.min(0).tolist(),
        max=flat.max(0).tolist(),
        q01=q[0].tolist(),
        q05=q[1].tolist(),
        q50=q[2].tolist(),
        q95=q[3].tolist(),
        q99=q[4].tolist(),
    )


def workspace_bounds(ee_pose: np.ndarray) -> Bounds:
    """Axis-aligned box of every end-effector position (all arms, all frames)."""
    pos = np.asarray(ee_pose, np.float64)[..., :3].reshape(-1, 3)
    if pos.shape[0] == 0:
        return Bounds(lo=[0.0] * 3, hi=[0.0] * 3)
    return Bounds(lo=pos.min(0).tolist(), hi=pos.max(0).tolist())


def scene_bounds(points: np.ndarray) -> Bounds:
    """Robust box of the scene: the 1st and 99th percentile of sampled valid points per axis."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if pts.shape[0] == 0:
        return Bounds(lo=[-1.0] * 3, hi=[1.0] * 3)
    lo, hi = np.quantile(pts, SCENE_QUANTILES, axis=0)
    return Bounds(lo=lo.tolist(), hi=hi.tolist())


MAX_SCENE_POINTS = 1_000_000


def statistics_from_shards(readers: list, names: list[str]) -> Statistics:
    """Statistics of a dataset read from its shards one array at a time.

    Peak memory is one low-dim array over the whole dataset (exact quantiles need every value)
    plus at most MAX_SCENE_POINTS scene points, strided evenly over the shards' samples.
    """
    stats = {}
    bounds = None
    for name in names:
        values = np.concatenate([np.asarray(r.read(name, slice(None))) for r in readers])
        stats[name.removeprefix("extras/")] = array_stats(values)
        if name == "ee_pose":
            bounds = workspace_bounds(values)
        del values
    total = sum(r.array("scene_sample").shape[0] for r in readers)
    stride = max(1, -(-total // MAX_SCENE_POINTS))
    scene = (
        np.concatenate([r.read_part("scene_sample", slice(None, None, stride)) for r in readers])
        if readers
        else np.zeros((0, 3))
    )
    return Statistics(
        arrays=stats,
        workspace_bounds=bounds,
        scene_bounds=scene_bounds(scene),
        scene_points_sampled=int(scene.shape[0]),
    )


def compute_statistics(arrays: dict[str, np.ndarray], scene_points: np.ndarray) -> Statistics:
    """All statistics of a dataset from its concatenated low-dim arrays and scene point sample."""
    return Statistics(
        arrays={name: array_stats(values) for name, values in arrays.items()},
        workspace_bounds=workspace_bounds(arrays["ee_pose"]),
        scene_bounds=scene_bounds(scene_points),
        scene_points_sampled=int(np.asarray(scene_points).reshape(-1, 3).shape[0]),
    )
