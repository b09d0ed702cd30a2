"""The in-memory unit a source reader hands to the shard writer: one frame of one episode."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class CameraFrame:
    """One camera at one instant, already in the dataset contract's conventions."""

    rgb: np.ndarray  # (H, W, 3) uint8
    intrinsics: np.ndarray  # (3, 3) OpenCV, positive focal lengths
    extrinsics: np.ndarray  # (4, 4) camera-to-world, OpenCV axes
    pointmap: np.ndarray | None = None  # (H, W, 3) world xyz metres, NaN invalid; None: RGB only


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
