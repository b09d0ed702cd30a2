"""What a 3D view of one episode shows: coloured scene points, camera frusta and end-effector paths.

Shared by the rerun recording (`geomola view`) and the PLY/GLB export (`geomola export ply|glb`),
so both draw the same geometry from the dataset's stored pointmaps, intrinsics and extrinsics.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from geomola.data.dataset import Episode
from geomola.errors import InputError

# A point filter (e.g. open3d voxel downsampling or outlier removal): (xyz, rgb) -> (xyz, rgb).
PointFilter = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class CameraView:
    """One camera at one frame: OpenCV intrinsics (3, 3), camera-to-world (4, 4), image size (w, h)."""

    name: str
    K: np.ndarray
    c2w: np.ndarray
    width: int
    height: int


def depth_cameras(episode: Episode, cameras: Sequence[str] | None = None) -> list[str]:
    """The cameras to draw: `cameras` (checked against the dataset) or every camera with depth."""
    specs = _specs(episode, cameras)
    return list(cameras) if cameras is not None else [c for c, s in specs.items() if s.has_depth]


def _specs(episode: Episode, cameras: Sequence[str] | None) -> dict:
    """The dataset's camera specs by name, after checking that every name in `cameras` is one of them."""
    specs = {c.name: c for c in episode.dataset.manifest.cameras}
    unknown = [c for c in cameras or () if c not in specs]
    if unknown:
        raise InputError(episode.dataset.path, f"has no camera {', '.join(unknown)} (cameras: {', '.join(specs)})")
    return specs


def subsample(xyz: np.ndarray, rgb: np.ndarray, max_points: int | None, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """At most max_points of the points, drawn uniformly without replacement (all of them when None or fewer)."""
    if max_points is None or len(xyz) <= max_points:
        return xyz, rgb
    keep = np.sort(np.random.default_rng(seed).choice(len(xyz), size=max_points, replace=False))
    return xyz[keep], rgb[keep]


def camera_points(episode: Episode, camera: str, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Valid world points (N, 3) float32 of one camera's pointmap at `frame` and their RGB (N, 3) uint8."""
    pm = episode.pointmap(camera, frame).reshape(-1, 3)
    rgb = episode.rgb(camera, frame).reshape(-1, 3)
    valid = np.isfinite(pm).all(axis=1)
    return pm[valid].astype(np.float32), rgb[valid].astype(np.uint8)


def scene_points(
    episode: Episode,
    frame: int,
    cameras: Sequence[str] | None = None,
    max_points: int | None = None,
    point_filter: PointFilter | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """The fused coloured point cloud of every depth camera at `frame`, filtered, then subsampled to max_points."""
    parts = [camera_points(episode, cam, frame) for cam in depth_cameras(episode, cameras)]
    xyz = np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, 3), np.float32)
    rgb = np.concatenate([p[1] for p in parts]) if parts else np.zeros((0, 3), np.uint8)
    if point_filter is not None and len(xyz):
        xyz, rgb = point_filter(xyz, rgb)
    return subsample(xyz, rgb, max_points, seed + frame)


def camera_views(episode: Episode, frame: int, cameras: Sequence[str] | None = None) -> list[CameraView]:
    """Every camera (with or without depth, unless `cameras` names some) at `frame`."""
    specs = _specs(episode, cameras)
    names = list(cameras) if cameras is not None else list(specs)
    views = []
    for cam in names:
        spec = specs[cam]
        views.append(
            CameraView(
                cam,
                episode.intrinsics(cam, frame).astype(np.float64),
                episode.extrinsics(cam, frame).astype(np.float64),
                int(spec.width),
                int(spec.height),
            )
        )
    return views


def frustum_segments(view: CameraView, depth: float = 0.1) -> np.ndarray:
    """The 8 line segments (8, 2, 3) of a camera's viewing pyramid, apex at the centre, base at `depth` metres."""
    corners_px = np.array([[0, 0], [view.width, 0], [view.width, view.height], [0, view.height]], np.float64)
    rays = np.linalg.solve(view.K, np.concatenate([corners_px, np.ones((4, 1))], axis=1).T).T  # z = 1
    base_cam = rays * depth
    base = base_cam @ view.c2w[:3, :3].T + view.c2w[:3, 3]
    apex = view.c2w[:3, 3]
    sides = [(apex, base[i]) for i in range(4)]
    rim = [(base[i], base[(i + 1) % 4]) for i in range(4)]
    return np.array(sides + rim, np.float64)


def ee_positions(episode: Episode) -> np.ndarray:
    """End-effector positions (T, n_arms, 3) of the whole episode."""
    return np.asarray(episode.get("ee_pose")[..., :3], np.float64)


def densify_segments(segments: np.ndarray, spacing: float = 0.005) -> np.ndarray:
    """Points (M, 3) every `spacing` metres along line segments (S, 2, 3), ends included."""
    out = []
    for a, b in np.asarray(segments, np.float64):
        n = max(int(np.ceil(np.linalg.norm(b - a) / spacing)), 1)
        out.append(a + (b - a) * np.linspace(0.0, 1.0, n + 1)[:, None])
    return np.concatenate(out) if out else np.zeros((0, 3))


def polyline_segments(path: np.ndarray) -> np.ndarray:
    """Consecutive segments (T-1, 2, 3) of a polyline (T, 3)."""
    path = np.asarray(path, np.float64)
    return np.stack([path[:-1], path[1:]], axis=1) if len(path) > 1 else np.zeros((0, 2, 3))
