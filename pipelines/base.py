"""What a source reader provides to the conversion driver.

A source finds its episode inputs, describes the dataset layout, opens an episode (cheap: reads
low-dimensional data, checks that every file is there, computes keyposes) and decodes single
frames. Opened episodes are plain picklable objects so frames can be decoded in worker processes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from geomola.data.frames import EpisodeMeta, Frame
from geomola.errors import InputError
from geomola.schemas.models import CameraSpec, KeyposeMethod


@dataclass(frozen=True)
class EpisodeInput:
    """One raw episode to convert: a stable key (for plans and resumes) and where it lives."""

    key: str
    path: str
    info: dict[str, Any] = field(default_factory=dict, hash=False, compare=False)


@dataclass
class DatasetLayout:
    """What every episode of a conversion has in common: cameras, arms, joints, extras, rate."""

    cameras: list[CameraSpec]
    n_arms: int
    joint_dim: int
    fps: float
    extras: dict[str, tuple[int, ...]]
    keypose_method: KeyposeMethod


@dataclass
class OpenedEpisode:
    """An episode whose low-dim data is read and checked; `context` is what decode_frame needs."""

    meta: EpisodeMeta
    context: Any


class Source(Protocol):
    """The interface every source module (rlbench, calvin, aloha) implements.

    A source may also define `input_files(item) -> list[Path]`, the raw files of an episode
    whose sizes and mtimes a resume compares (default: every file at `item.path`).
    """

    name: str

    def discover(self, raw: Path) -> list[EpisodeInput]:
        """All episode inputs under `raw`, in a stable order; InputError when there are none."""

    def layout(self, first: OpenedEpisode) -> DatasetLayout:
        """The dataset layout, decided from the first episode that opens."""

    def open_episode(self, item: EpisodeInput) -> OpenedEpisode:
        """Read low-dim data and check the episode's files; InputError naming file and problem."""

    def decode_frames(self, context: Any, frames: Sequence[int]) -> list[Frame]:
        """Decode frames of an opened episode into the dataset contract."""

    def options(self) -> dict[str, Any]:
        """The conversion options to record in the manifest (and compare on resume)."""


def frame_at(context: Any, t: int, cameras: dict) -> Frame:
    """Frame t from an opened episode's per-frame low-dim arrays (`ee_pose`, `gripper`,
    `gripper_raw`, `joints`, `extras`) and its decoded cameras."""
    return Frame(
        cameras=cameras,
        ee_pose=context.ee_pose[t],
        gripper=context.gripper[t],
        gripper_raw=context.gripper_raw[t],
        joints=context.joints[t],
        extras={k: v[t] for k, v in context.extras.items()},
    )


LOW_DIM_FIELDS = ("ee_pose", "gripper", "gripper_raw", "joints")


def check_finite(opened: OpenedEpisode) -> None:
    """Refuse an opened episode whose poses, gripper, joints or extras hold NaN or Inf, naming the frame.

    Non-finite values would reach the manifest's statistics (NaN is not valid JSON) and the
    workspace bounds, and train a policy on garbage.
    """
    ctx = opened.context
    arrays = {name: getattr(ctx, name) for name in LOW_DIM_FIELDS if hasattr(ctx, name)}
    arrays.update({f"extras/{k}": v for k, v in getattr(ctx, "extras", {}).items()})
    for name, values in arrays.items():
        arr = np.asarray(values)
        if not np.issubdtype(arr.dtype, np.floating):
            continue
        bad = ~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1)
        if bad.any():
            t = int(np.argmax(bad))
            frame_file = getattr(ctx, "paths", None)
            where = f" ({frame_file[t]})" if frame_file is not None else ""
            raise InputError(
                opened.meta.source_path,
                f"frame {t}{where}: {name} holds NaN or Inf ({int(bad.sum())} of {len(arr)} frames); source poses and joints must be finite",
            )
