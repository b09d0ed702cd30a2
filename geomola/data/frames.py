"""The in-memory unit a source reader hands to the shard writer: one frame of one episode."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geomola.data.stage_times import stage
from geomola.geometry.backproject import RayCache

_RAYS = RayCache()  # ray tables kept across the frames a process encodes


@dataclass
class CameraFrame:
    """One camera at one instant, already in the dataset contract's conventions.

    Its 3D points come as `depth` (what the depth sensors give: the store back-projects it, or keeps it
    with the cameras when a dataset stores depth) or as a ready `pointmap` (sources that hold point
    clouds). `size` asks the store to resize the frame to (height, width) first.
    """

    rgb: np.ndarray  # (H, W, 3) uint8
    intrinsics: np.ndarray  # (3, 3) OpenCV, positive focal lengths
    extrinsics: np.ndarray  # (4, 4) camera-to-world, OpenCV axes
    pointmap: np.ndarray | None = None  # (H, W, 3) world xyz metres, NaN invalid
    depth: np.ndarray | None = None  # (H, W) float32 camera-z metres, NaN invalid; neither: RGB only
    size: tuple[int, int] | None = None  # store resized to (height, width); None: as it is

    @property
    def has_points(self) -> bool:
        """Whether the frame carries 3D points (depth or a pointmap)."""
        return self.pointmap is not None or self.depth is not None

    def world_points(self) -> np.ndarray | None:
        """The (H, W, 3) float32 world pointmap at the frame's own resolution: the given one, or its depth
        back-projected (ray tables cached per camera in this process)."""
        if self.pointmap is not None or self.depth is None:
            return self.pointmap
        with stage("backproject"):
            return _RAYS.backproject(self.depth, self.intrinsics, self.extrinsics)


@dataclass
class Frame:
    """Every per-frame quantity the store keeps, for n_arms arms and J joints."""

    cameras: dict[str, CameraFrame]
    ee_pose: np.ndarray  # (n_arms, 7) xyz + quaternion xyzw
    gripper: np.ndarray  # (n_arms,) 1 open, 0 closed
    gripper_raw: np.ndarray  # (n_arms,) the source's own gripper value
    joints: np.ndarray  # (J,)
    extras: dict[str, np.ndarray] = field(default_factory=dict)


@dataclass
class EpisodeMeta:
    """What a reader knows about an episode before its frames are decoded."""

    source_path: str
    task: str
    length: int
    instructions: list[str] = field(default_factory=list)
    variation: int | None = None
    keyposes: list[int] = field(default_factory=list)
    lang_embedding: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
