"""The Python API over any converted dataset: `geomola.open_dataset(OUT)`.

A `Dataset` holds the manifest and the episode records; `Episode` reads arrays lazily by name.
Every later stage (samplers, CLI, evaluation) reads through this module only.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from functools import cached_property
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from geomola.data.camera_storage import DepthPointmaps
from geomola.data.store import ShardReader, half_to_float
from geomola.errors import InputError
from geomola.schemas.models import CameraSpec, EpisodeRecord, Manifest, Statistics

MANIFEST_NAME = "manifest.json"
LOW_DIM_ARRAYS = ("ee_pose", "gripper", "gripper_raw", "joints")
CAMERA_ARRAYS = ("rgb", "pointmap", "depth", "intrinsics", "extrinsics")
GEOMETRY_FROM = ("depth", "intrinsics", "extrinsics")  # what a pointmap is derived from where depth is stored

FrameSelection = int | slice | Sequence[int] | np.ndarray | None


def read_manifest(root: Path) -> Manifest:
    """Parse and validate `root/manifest.json`, with an error naming the file on any problem."""
    path = Path(root) / MANIFEST_NAME
    if not path.is_file():
        raise InputError(root, f"not a GeoMoLa dataset: {MANIFEST_NAME} is missing")
    try:
        return Manifest.model_validate(json.loads(path.read_text()))
    except json.JSONDecodeError as exc:
        raise InputError(path, f"is not valid JSON ({exc})") from None
    except ValidationError as exc:
        raise InputError(path, f"does not match the manifest schema:\n{exc}") from None


class Dataset:
    """A converted dataset: manifest, statistics, episode records, and random access to frames."""

    def __init__(self, root: str | Path):
        self.path = Path(root)
        self.manifest = read_manifest(self.path)
        self._shards: dict[int, ShardReader] = {}
        self.episodes: list[EpisodeRecord] = []
        for shard_id, info in enumerate(self.manifest.shards):
            meta = self.shard(shard_id).meta
            expected = info.episode_end - info.episode_start
            if len(meta.episodes) != expected:
                raise InputError(
                    self.path / info.path, f"holds {len(meta.episodes)} episodes, the manifest says {expected}"
                )
            for local, rec in enumerate(meta.episodes):
                self.episodes.append(rec.model_copy(update={"index": info.episode_start + local, "shard": shard_id}))

    def shard(self, shard_id: int) -> ShardReader:
        """The reader of shard `shard_id`, opened on first use."""
        if shard_id not in self._shards:
            self._shards[shard_id] = ShardReader(self.path / self.manifest.shards[shard_id].path)
        return self._shards[shard_id]

    def __len__(self) -> int:
        return len(self.episodes)

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r}, source={self.manifest.source}, episodes={len(self)}, frames={self.num_frames})"

    @property
    def num_episodes(self) -> int:
        """Number of episodes."""
        return len(self.episodes)

    @property
    def num_frames(self) -> int:
        """Total number of frames over all episodes."""
        return self.manifest.num_frames

    @property
    def statistics(self) -> Statistics:
        """Statistics and bounds computed at conversion."""
        return self.manifest.statistics

    @property
    def camera_names(self) -> list[str]:
        """Names of the stored cameras, in manifest order."""
        return [c.name for c in self.manifest.cameras]

    def camera(self, name: str) -> CameraSpec:
        """The manifest's spec of camera `name`."""
        return next(c for c in self.manifest.cameras if c.name == name)

    @cached_property
    def pointmaps_of_depth(self) -> DepthPointmaps:
        """Derives pointmaps from stored depth (ray tables cached per camera)."""
        return DepthPointmaps()

    def episode(self, index: int) -> Episode:
        """Episode `index` (global), reading its arrays lazily."""
        if not 0 <= index < len(self.episodes):
            raise IndexError(f"episode {index} out of range (dataset has {len(self.episodes)})")
        return Episode(self, self.episodes[index])

    def read_frames(self, episode: int, frames: FrameSelection, names: Sequence[str]) -> dict[str, np.ndarray]:
        """Arrays `names` (e.g. 'front/rgb', 'ee_pose') at `frames` of `episode`, in one pass."""
        ep = self.episode(episode)
        return {name: ep.get(name, frames) for name in names}


class Episode:
    """One episode: its record, and arrays by name read on demand."""

    def __init__(self, dataset: Dataset, record: EpisodeRecord):
        self.dataset = dataset
        self.record = record
        self._reader = dataset.shard(record.shard)

    index = property(lambda self: self.record.index, doc="global episode index")
    length = property(lambda self: self.record.length, doc="number of frames")
    task = property(lambda self: self.record.task, doc="task name")
    instructions = property(lambda self: list(self.record.instructions), doc="instruction paraphrases")
    camera_names = property(lambda self: self.dataset.camera_names, doc="stored cameras")

    def __len__(self) -> int:
        return self.record.length

    def __repr__(self) -> str:
        return f"Episode({self.index}, task={self.task!r}, length={self.length})"

    @property
    def keyposes(self) -> np.ndarray:
        """Keypose frame indices within the episode."""
        return np.asarray(self.record.keyposes, dtype=np.int64)

    @cached_property
    def lang_embedding(self) -> np.ndarray | None:
        """The stored sentence embedding of the instruction, or None."""
        if not self.record.has_lang_embedding:
            return None
        shard_meta = self._reader.meta
        local = next(i for i, r in enumerate(shard_meta.episodes) if r.frame_start == self.record.frame_start)
        return np.asarray(self._reader.read_part("lang_embedding", local), np.float32)

    def _rows(self, frames: FrameSelection):
        """Shard-level rows of an episode-level frame selection, checked against the length."""
        start, n = self.record.frame_start, self.record.length
        if frames is None:
            return slice(start, start + n)
        if isinstance(frames, slice):
            lo, hi, step = frames.indices(n)
            return slice(start + lo, start + hi, step) if step == 1 else start + np.arange(lo, hi, step)
        if isinstance(frames, (int, np.integer)):
            if not -n <= frames < n:
                raise IndexError(f"frame {frames} out of range for episode {self.index} of length {n}")
            return start + int(frames) % n
        idx = np.asarray(frames, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise IndexError(f"frames {idx.min()}..{idx.max()} out of range for episode {self.index} of length {n}")
        return start + idx

    def get(self, name: str, frames: FrameSelection = None) -> np.ndarray:
        """Array `name` at `frames`: 'CAM/rgb|pointmap|intrinsics|extrinsics', 'CAM/depth' (where a dataset stores
        depth; its pointmaps are then derived from it), 'ee_pose', 'gripper', 'gripper_raw', 'joints', 'ee_state',
        or 'extras/NAME'."""
        rows = self._rows(frames)
        if name == "ee_state":
            pose = self.get("ee_pose", frames)
            return np.concatenate([pose, self.get("gripper", frames)[..., None]], axis=-1)
        if "/" in name and not name.startswith("extras/"):
            cam, field = name.split("/", 1)
            if cam not in self.dataset.camera_names or field not in CAMERA_ARRAYS:
                raise KeyError(f"unknown array {name!r}; cameras {self.dataset.camera_names}, fields {CAMERA_ARRAYS}")
            spec = self.dataset.camera(cam)
            if field == "pointmap" and spec.geometry == "depth":
                return self._derived_pointmap(cam, rows)
            if field in ("pointmap", "depth") and (not spec.has_depth or field != spec.geometry):
                stores = spec.geometry if spec.has_depth else "RGB only"
                raise KeyError(f"camera {cam!r} stores {stores}; it has no {field!r} array")
            out = self._read_sorted(f"cameras/{cam}/{field}", rows)
            return half_to_float(out) if field in ("pointmap", "depth") else out
        if name not in LOW_DIM_ARRAYS and not name.startswith("extras/"):
            raise KeyError(f"unknown array {name!r}")
        return self._read_sorted(name, rows)

    def _derived_pointmap(self, cam: str, rows) -> np.ndarray:
        """float32 world pointmaps of camera `cam` at shard `rows`, derived from its stored depth and cameras."""
        depth, K, c2w = (self._read_sorted(f"cameras/{cam}/{f}", rows) for f in GEOMETRY_FROM)
        if depth.ndim == 2:  # one frame
            return self.dataset.pointmaps_of_depth(depth[None], K[None], c2w[None])[0]
        return self.dataset.pointmaps_of_depth(depth, K, c2w)

    def _read_sorted(self, name: str, rows) -> np.ndarray:
        """Read rows in any order, going to the store in ascending order."""
        if isinstance(rows, (slice, int)):
            return self._reader.read(name, rows)
        order = np.argsort(rows, kind="stable")
        uniq, inverse = np.unique(rows[order], return_inverse=True)
        data = self._reader.read(name, uniq)[inverse]
        out = np.empty_like(data)
        out[order] = data
        return out

    def __getitem__(self, name: str) -> np.ndarray:
        return self.get(name)

    def rgb(self, cam: str, frames: FrameSelection = None) -> np.ndarray:
        """RGB frames of camera `cam`, uint8 (T, H, W, 3)."""
        return self.get(f"{cam}/rgb", frames)

    def pointmap(self, cam: str, frames: FrameSelection = None) -> np.ndarray:
        """World-frame pointmaps of camera `cam`, float32 (T, H, W, 3), NaN where invalid."""
        return self.get(f"{cam}/pointmap", frames)

    def intrinsics(self, cam: str, frames: FrameSelection = None) -> np.ndarray:
        """OpenCV intrinsics of camera `cam`, (T, 3, 3)."""
        return self.get(f"{cam}/intrinsics", frames)

    def extrinsics(self, cam: str, frames: FrameSelection = None) -> np.ndarray:
        """Camera-to-world extrinsics of camera `cam` (OpenCV axes), (T, 4, 4)."""
        return self.get(f"{cam}/extrinsics", frames)


def open_dataset(path: str | Path) -> Dataset:
    """Open a converted GeoMoLa dataset folder (the output of `geomola convert`)."""
    return Dataset(path)
