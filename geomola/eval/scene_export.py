"""`geomola export ply|glb`: one frame's scene as a file any 3D viewer opens (trimesh).

GLB: named nodes `scene_points` (coloured points of every depth camera), `frustum_CAM` (each
camera's viewing pyramid as lines), `ee_path_armA` (the whole end-effector path as a line),
`keyposes_armA` and `ee_armA` (keypose and current end-effector positions as points); glTF is
Y-up, so every node carries the world's Z-up -> Y-up rotation and the stored vertices stay world
metres. PLY holds one coloured point cloud (PLY has no lines that viewers agree on): the scene points
followed by points every 5 mm along the frusta and the path, in their marker colours.
Needs the `viz` extra (trimesh).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from geomola.data.dataset import Dataset
from geomola.errors import ConfigError, InputError
from geomola.eval.scene_points import (
    PointFilter,
    camera_views,
    densify_segments,
    ee_positions,
    frustum_segments,
    polyline_segments,
    scene_points,
)

FRUSTUM_COLOUR, PATH_COLOUR = (60, 140, 255), (250, 200, 20)
KEYPOSE_COLOUR, EE_COLOUR = (255, 120, 0), (220, 40, 40)
# glTF's +Y is up; the datasets' world is +Z up: (x, y, z) -> (x, z, -y).
Z_UP_TO_Y_UP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], np.float64)
Format = Literal["ply", "glb"]


@dataclass
class SceneFrame:
    """What one frame's export holds, in world metres: points with colours and named line sets."""

    points: np.ndarray
    colours: np.ndarray
    lines: dict[str, tuple[np.ndarray, tuple[int, int, int]]] = field(default_factory=dict)
    markers: dict[str, tuple[np.ndarray, tuple[int, int, int]]] = field(default_factory=dict)


def _trimesh() -> Any:
    """The trimesh module, or a clear error naming the extra that installs it."""
    try:
        import trimesh
    except ImportError as exc:
        raise ConfigError(f"trimesh is needed to export PLY/GLB ({exc}): pip install 'geomola[viz]'") from None
    return trimesh


def scene_frame(
    ds: Dataset,
    episode: int,
    frame: int,
    cameras: Sequence[str] | None = None,
    max_points: int | None = None,
    point_filter: PointFilter | None = None,
    frustum_depth: float = 0.1,
) -> SceneFrame:
    """Gather the points, frusta, end-effector paths and keyposes of `frame` of `episode`."""
    ep = ds.episode(episode)
    if not 0 <= frame < ep.length:
        raise InputError(ds.path, f"episode {episode} has frames 0..{ep.length - 1}, not {frame}")
    xyz, rgb = scene_points(ep, frame, cameras, max_points, point_filter)
    out = SceneFrame(xyz, rgb)
    for view in camera_views(ep, frame, cameras):
        out.lines[f"frustum_{view.name}"] = (frustum_segments(view, frustum_depth), FRUSTUM_COLOUR)
    pose = ee_positions(ep)
    keys = [int(k) for k in ep.keyposes]
    for arm in range(pose.shape[1]):
        out.lines[f"ee_path_arm{arm}"] = (polyline_segments(pose[:, arm]), PATH_COLOUR)
        if keys:
            out.markers[f"keyposes_arm{arm}"] = (pose[keys, arm], KEYPOSE_COLOUR)
        out.markers[f"ee_arm{arm}"] = (pose[frame : frame + 1, arm], EE_COLOUR)
    return out


def _rgba(colours: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 -> (N, 4) uint8 with opaque alpha."""
    return np.concatenate([colours, np.full((len(colours), 1), 255, np.uint8)], axis=1)


def ply_points(scene: SceneFrame, spacing: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
    """The PLY's one cloud: scene points, then points along every line set and the markers, coloured."""
    xyz, rgb = [scene.points.astype(np.float64)], [scene.colours]
    for segments, colour in scene.lines.values():
        pts = densify_segments(segments, spacing)
        xyz.append(pts)
        rgb.append(np.tile(np.array(colour, np.uint8), (len(pts), 1)))
    for pts, colour in scene.markers.values():
        xyz.append(np.asarray(pts, np.float64))
        rgb.append(np.tile(np.array(colour, np.uint8), (len(pts), 1)))
    return np.concatenate(xyz), np.concatenate(rgb)


def _glb_scene(scene: SceneFrame) -> Any:
    """A trimesh.Scene of named point clouds and line paths, each node rotated to glTF's Y-up."""
    trimesh = _trimesh()
    out = trimesh.Scene()
    out.add_geometry(
        trimesh.PointCloud(scene.points, colors=_rgba(scene.colours)),
        node_name="scene_points",
        geom_name="scene_points",
        transform=Z_UP_TO_Y_UP,
    )
    for name, (segments, colour) in scene.lines.items():
        if not len(segments):
            continue
        path = trimesh.load_path(segments)
        path.colors = np.tile(np.array([*colour, 255], np.uint8), (len(path.entities), 1))
        out.add_geometry(path, node_name=name, geom_name=name, transform=Z_UP_TO_Y_UP)
    for name, (pts, colour) in scene.markers.items():
        cloud = trimesh.PointCloud(pts, colors=np.tile(np.array([*colour, 255], np.uint8), (len(pts), 1)))
        out.add_geometry(cloud, node_name=name, geom_name=name, transform=Z_UP_TO_Y_UP)
    return out


def export_scene(
    ds: Dataset, episode: int, frame: int, out: str | Path, fmt: Format | None = None, **options: Any
) -> Path:
    """Write the scene of `frame` of `episode` as PLY or GLB (from the suffix unless `fmt`), atomically.

    options go to `scene_frame` (cameras, max_points, point_filter, frustum_depth).
    """
    trimesh = _trimesh()
    out = Path(out)
    fmt = fmt or out.suffix.lower().lstrip(".")  # type: ignore[assignment]
    if fmt not in ("ply", "glb"):
        raise ConfigError(f"{out}: export format must be ply or glb, got {fmt!r}")
    scene = scene_frame(ds, episode, frame, **options)
    if fmt == "ply":
        xyz, rgb = ply_points(scene)
        data = trimesh.PointCloud(xyz, colors=_rgba(rgb)).export(file_type="ply")
    else:
        data = _glb_scene(scene).export(file_type="glb")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(out)
    return out
