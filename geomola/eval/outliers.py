"""Point-cloud clean-up with open3d: voxel downsampling and statistical outlier removal.

Depth edges leave "flying points" between foreground and background; statistical outlier removal
drops points whose mean distance to their k nearest neighbours is far above the cloud's average.
Used by the 3D views (`--voxel`, `--clean`) and by the future-pointmap Chamfer evaluation.
Needs the optional `viz` extra (open3d-cpu).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from geomola.errors import ConfigError

NEIGHBOURS = 20
STD_RATIO = 2.0


def _open3d() -> Any:
    """The open3d module, or a clear error naming the extra that installs it."""
    try:
        import open3d
    except ImportError as exc:
        raise ConfigError(f"open3d is needed here ({exc}): pip install 'geomola[viz]' (open3d-cpu)") from None
    return open3d


def _cloud(xyz: np.ndarray, rgb: np.ndarray | None = None) -> Any:
    """An open3d PointCloud of (N, 3) points and optional (N, 3) uint8 colours."""
    o3d = _open3d()
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.asarray(xyz, np.float64).reshape(-1, 3))
    if rgb is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(rgb, np.float64).reshape(-1, 3) / 255.0)
    return pcd


def inlier_mask(xyz: np.ndarray, neighbours: int = NEIGHBOURS, std_ratio: float = STD_RATIO) -> np.ndarray:
    """Bool mask (N,) of the points kept by open3d's statistical outlier removal.

    A point is dropped when its mean distance to its `neighbours` nearest points exceeds the
    mean of that distance over the cloud by more than `std_ratio` standard deviations.
    """
    if neighbours < 1 or std_ratio <= 0:
        raise ConfigError(f"outlier removal needs neighbours >= 1 and std_ratio > 0, got {neighbours}, {std_ratio}")
    xyz = np.asarray(xyz).reshape(-1, 3)
    mask = np.zeros(len(xyz), bool)
    if len(xyz) <= neighbours:
        mask[:] = True
        return mask
    _, kept = _cloud(xyz).remove_statistical_outlier(nb_neighbors=neighbours, std_ratio=std_ratio)
    mask[np.asarray(kept, np.int64)] = True
    return mask


def remove_outliers(
    xyz: np.ndarray, rgb: np.ndarray, neighbours: int = NEIGHBOURS, std_ratio: float = STD_RATIO
) -> tuple[np.ndarray, np.ndarray]:
    """The points (and their colours) that statistical outlier removal keeps."""
    keep = inlier_mask(xyz, neighbours, std_ratio)
    return xyz[keep], rgb[keep]


def voxel_downsample(xyz: np.ndarray, rgb: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel of edge `voxel` metres: the mean position and mean colour of its points.

    open3d lays the grid from half a voxel below the cloud's minimum corner."""
    if voxel <= 0:
        raise ConfigError(f"voxel size must be positive, got {voxel}")
    down = _cloud(xyz, rgb).voxel_down_sample(float(voxel))
    out_rgb = np.clip(np.rint(np.asarray(down.colors) * 255.0), 0, 255).astype(np.uint8)
    return np.asarray(down.points, np.float32), out_rgb


def make_point_filter(
    voxel: float | None = None, clean: bool = False, neighbours: int = NEIGHBOURS, std_ratio: float = STD_RATIO
):
    """A (xyz, rgb) -> (xyz, rgb) filter: outlier removal first (on the full cloud), then voxel downsampling.

    None when neither is asked for, so callers that never need open3d never import it.
    """
    if voxel is None and not clean:
        return None
    _open3d()  # fail before any work when the extra is missing

    def apply(xyz: np.ndarray, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if clean:
            xyz, rgb = remove_outliers(xyz, rgb, neighbours, std_ratio)
        if voxel is not None:
            xyz, rgb = voxel_downsample(xyz, rgb, voxel)
        return xyz, rgb

    return apply
