"""Several converted datasets read as one, for pretraining on all of them (`geomola pretrain --data A --data B`).

`DatasetUnion` numbers the episodes across its parts (episode i of part k is `offsets[k] + i`) and
reads each frame from the part that holds it, so frame windows, the latent cache and the held-out
split work on it as on one dataset. Its scene box is the quantile box over the scene samples of
all parts together (as one dataset's is over its own). It has no single manifest: windows over it
need an image size (pretraining always gives one).
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cached_property
from pathlib import Path
from typing import NoReturn

import numpy as np

from geomola.data.dataset import Dataset, Episode, FrameSelection, open_dataset
from geomola.data.stats import scene_bounds_of_shards
from geomola.errors import ConfigError
from geomola.schemas.models import Bounds, EpisodeRecord


class DatasetUnion:
    """The episodes of `parts` (converted datasets) in order, behind the reading API of one `Dataset`."""

    def __init__(self, parts: Sequence[Dataset]):
        if len(parts) < 2:
            raise ConfigError(f"a union of datasets needs at least two, got {len(parts)}")
        self.parts = list(parts)
        self.path = " + ".join(str(p.path) for p in self.parts)  # for messages
        self.offsets = np.concatenate([[0], np.cumsum([len(p) for p in self.parts])]).astype(np.int64)
        self.episodes: list[EpisodeRecord] = [rec for p in self.parts for rec in p.episodes]
        first = self.parts[0].camera_names
        self.camera_names = [c for c in first if all(c in p.camera_names for p in self.parts)]

    def __len__(self) -> int:
        return len(self.episodes)

    def __repr__(self) -> str:
        return f"DatasetUnion({[str(p.path) for p in self.parts]}, episodes={len(self)})"

    @property
    def manifest(self) -> NoReturn:
        """Refused: the parts have their own manifests (camera sizes, statistics)."""
        raise ConfigError(f"{self.path}: several datasets have no single manifest (give the windows an image size)")

    @cached_property
    def scene_bounds(self) -> Bounds:
        """The scene box over all parts' scene samples together."""
        return scene_bounds_of_shards([p.shard(i) for p in self.parts for i in range(len(p.manifest.shards))])[0]

    def locate(self, episode: int) -> tuple[int, int]:
        """(part, episode index within it) of union episode `episode`."""
        if not 0 <= episode < len(self):
            raise IndexError(f"episode {episode} out of range (the datasets have {len(self)} together)")
        k = int(np.searchsorted(self.offsets, episode, side="right") - 1)
        return k, int(episode - self.offsets[k])

    def episode(self, index: int) -> Episode:
        """Episode `index` of the union, read from its part."""
        k, local = self.locate(index)
        return self.parts[k].episode(local)

    def read_frames(self, episode: int, frames: FrameSelection, names: Sequence[str]) -> dict[str, np.ndarray]:
        """Arrays `names` at `frames` of union episode `episode`, from its part."""
        k, local = self.locate(episode)
        return self.parts[k].read_frames(local, frames, names)


def dataset_parts(ds: object) -> list:
    """The converted datasets behind `ds`: a union's parts, else `ds` alone."""
    return list(ds.parts) if isinstance(ds, DatasetUnion) else [ds]


def scene_bounds_of(ds: object) -> Bounds:
    """The scene box pointmaps are normalised by: a union's combined box, else the dataset's statistics'."""
    return ds.scene_bounds if isinstance(ds, DatasetUnion) else ds.statistics.scene_bounds


def open_datasets(paths: Sequence[str | Path]) -> Dataset | DatasetUnion:
    """The converted dataset at the one path, or the union of those at several (a path given twice is an error)."""
    if not paths:
        raise ConfigError("no dataset given")
    resolved = [Path(p).resolve() for p in paths]
    twice = sorted({str(p) for p in resolved if resolved.count(p) > 1})
    if twice:
        raise ConfigError(f"{twice[0]}: dataset given twice")
    parts = [open_dataset(p) for p in paths]
    return parts[0] if len(parts) == 1 else DatasetUnion(parts)
