"""Typed models of the dataset contract: the manifest and the per-episode records.

These pydantic models are the single source of truth; the JSON Schema files beside this module
are generated from them (`python -m geomola.schemas.generate`) and a test fails when they drift.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

SCHEMA_VERSION = "1.2"  # 1.1: a crc32c per chunk of every array (geomola.data.checksums); 1.2: CameraSpec.geometry


class _Strict(BaseModel):
    """Base model that refuses unknown keys so that typos in a manifest are caught."""

    model_config = ConfigDict(extra="forbid")


class Conventions(_Strict):
    """The fixed conventions every converted dataset follows, recorded for the reader."""

    length_unit: Literal["m"] = "m"
    camera: Literal["opencv"] = "opencv"
    extrinsics: Literal["camera_to_world"] = "camera_to_world"
    quaternion: Literal["xyzw"] = "xyzw"
    gripper: Literal["1=open,0=closed"] = "1=open,0=closed"
    pointmap: Literal["float16 world xyz, NaN invalid"] = "float16 world xyz, NaN invalid"


class CameraSpec(_Strict):
    """A camera stored in the dataset: its name and stored image size."""

    name: str
    height: int = Field(gt=0)
    width: int = Field(gt=0)
    has_depth: bool = True
    geometry: Literal["pointmap", "depth"] = Field(
        "pointmap",
        description="how its 3D points are stored: pointmap (float16 world xyz per pixel) or depth (float16 camera-z "
        "metres per pixel, with the per-frame cameras: the pointmap is derived on read)",
    )


class ArrayStats(_Strict):
    """Per-channel statistics of one array over all frames (last dim flattened over arms)."""

    count: int
    mean: list[float]
    std: list[float]
    min: list[float]
    max: list[float]
    q01: list[float]
    q05: list[float]
    q50: list[float]
    q95: list[float]
    q99: list[float]


class Bounds(_Strict):
    """An axis-aligned box in the world frame (metres)."""

    lo: list[float] = Field(min_length=3, max_length=3)
    hi: list[float] = Field(min_length=3, max_length=3)


class Statistics(_Strict):
    """Dataset statistics computed at conversion, so that nobody writes bounds files by hand."""

    arrays: dict[str, ArrayStats]
    workspace_bounds: Bounds
    scene_bounds: Bounds
    scene_points_sampled: int = 0


class KeyposeMethod(_Strict):
    """Which keypose heuristic produced the episodes' keyposes, with its parameters."""

    name: str
    params: dict[str, Any] = Field(default_factory=dict)


class ShardInfo(_Strict):
    """One shard folder and the global episode range [episode_start, episode_end) it holds."""

    path: str
    episode_start: int
    episode_end: int
    num_frames: int


class SkippedInput(_Strict):
    """A raw input the converter left out under `--on-error skip`, with the reason."""

    path: str
    reason: str


class EpisodeRecord(_Strict):
    """Everything per episode that is not a per-frame array."""

    index: int = Field(ge=0, description="global episode index in the dataset")
    shard: int = Field(ge=0)
    frame_start: int = Field(ge=0, description="first frame of the episode inside its shard")
    length: int = Field(gt=0)
    source_path: str
    task: str
    instructions: list[str] = Field(default_factory=list)
    variation: int | None = None
    keyposes: list[int] = Field(default_factory=list)
    has_lang_embedding: bool = False
    extra: dict[str, Any] = Field(default_factory=dict)


class Manifest(_Strict):
    """The dataset's table of contents: `OUT/manifest.json`."""

    schema_version: str = SCHEMA_VERSION
    source: str
    created_by: str
    conventions: Conventions = Field(default_factory=Conventions)
    fps: float = Field(gt=0)
    n_arms: int = Field(ge=1)
    joint_dim: int = Field(ge=0)
    cameras: list[CameraSpec]
    num_episodes: int = Field(ge=0)
    num_frames: int = Field(ge=0)
    keypose_method: KeyposeMethod
    conversion: dict[str, Any] = Field(default_factory=dict)
    extras: dict[str, list[int]] = Field(
        default_factory=dict, description="source-specific per-frame arrays and their frame shape"
    )
    statistics: Statistics
    shards: list[ShardInfo]
    skipped: list[SkippedInput] = Field(default_factory=list)


class ShardMeta(_Strict):
    """Attributes stored in each shard's root group: its episodes."""

    schema_version: str = SCHEMA_VERSION
    episodes: list[EpisodeRecord]
    num_frames: int
    skipped: list[SkippedInput] = Field(default_factory=list)
