"""Dataset statistics computed at conversion: moments, true quantiles and workspace bounds."""

from __future__ import annotations

from collections.abc import Callable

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
    pts = np.asarray(points).reshape(-1, 3)
    valid = np.isfinite(pts).all(axis=1)
    return _bounds_by_axis(lambda axis: pts[valid, axis])


def _bounds_by_axis(column: Callable[[int], np.ndarray]) -> Bounds:
    """The SCENE_QUANTILES box of the valid points whose coordinates on each axis `column(axis)` gives.

    One axis at a time in float64, the points kept in their own dtype: a third of the memory of
    converting them all (the peak of a conversion otherwise grew with its episodes).
    """
    lo, hi = [], []
    for axis in range(3):
        values = np.asarray(column(axis)).astype(np.float64)
        if values.size == 0:
            return Bounds(lo=[-1.0] * 3, hi=[1.0] * 3)
        q = np.quantile(values, SCENE_QUANTILES, overwrite_input=True)
        lo.append(float(q[0]))
        hi.append(float(q[1]))
        del values
    return Bounds(lo=lo, hi=hi)


def _shards_scene_column(readers: list, stride: int, axis: int) -> np.ndarray:
    """One coordinate of the valid scene samples of every shard (every `stride`-th point), read shard by shard."""
    parts = []
    for r in readers:
        pts = r.read_part("scene_sample", slice(None, None, stride))
        parts.append(pts[np.isfinite(pts).all(axis=1), axis])
        del pts
    return np.concatenate(parts) if parts else np.zeros(0, np.float32)


MAX_SCENE_POINTS = 1_000_000


def statistics_from_shards(readers: list, names: list[str]) -> Statistics:
    """Statistics of a dataset read from its shards one array at a time.

    Peak memory is one low-dim array over the whole dataset (exact quantiles need every value)
    plus one coordinate of at most MAX_SCENE_POINTS scene points, strided evenly over the shards'
    samples (read once per axis).
    """
    stats = {}
    bounds = None
    for name in names:
        values = np.concatenate([np.asarray(r.read(name, slice(None))) for r in readers])
        stats[name.removeprefix("extras/")] = array_stats(values)
        if name == "ee_pose":
            bounds = workspace_bounds(values)
        del values
    scene, sampled = scene_bounds_of_shards(readers)
    return Statistics(arrays=stats, workspace_bounds=bounds, scene_bounds=scene, scene_points_sampled=sampled)


def scene_bounds_of_shards(readers: list) -> tuple[Bounds, int]:
    """The scene box of the shards' scene samples together (at most MAX_SCENE_POINTS of them, strided
    evenly) and how many points it saw: one dataset's at conversion, several datasets' for a
    pretraining run on all of them (the same quantiles over the union of their samples)."""
    total = sum(r.array("scene_sample").shape[0] for r in readers)
    stride = max(1, -(-total // MAX_SCENE_POINTS))
    bounds = _bounds_by_axis(lambda axis: _shards_scene_column(readers, stride, axis))
    return bounds, sum(len(range(0, r.array("scene_sample").shape[0], stride)) for r in readers)


def compute_statistics(arrays: dict[str, np.ndarray], scene_points: np.ndarray) -> Statistics:
    """All statistics of a dataset from its concatenated low-dim arrays and scene point sample."""
    return Statistics(
        arrays={name: array_stats(values) for name, values in arrays.items()},
        workspace_bounds=workspace_bounds(arrays["ee_pose"]),
        scene_bounds=scene_bounds(scene_points),
        scene_points_sampled=int(np.asarray(scene_points).reshape(-1, 3).shape[0]),
    )
