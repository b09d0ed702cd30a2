"""An export's metadata shaped like a converted Dataset's (manifest, statistics, episode records), and
`open_training_data`: a converted dataset's random-access sets or an export's shard streams."""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from typing import Any

import numpy as np
from torch.utils.data import Dataset as TorchDataset

from geomola.data.dataset import open_dataset
from geomola.data.wds_input import ShardSamples
from geomola.data.wds_shards import ShardSource, is_webdataset_path, read_url_bytes, read_url_text, resolve_shards
from geomola.errors import ConfigError, InputError
from geomola.schemas.models import EpisodeRecord, Manifest, Statistics

# --- metadata of an export, shaped like a Dataset's --------------------------------------------


class ExportedEpisode:
    """An episode's record (and sentence embedding) from an export; its frames live only in the shards."""

    def __init__(self, record: EpisodeRecord, lang_embedding: np.ndarray | None, where: str):
        self.record, self.lang_embedding, self._where = record, lang_embedding, where

    index = property(lambda self: self.record.index, doc="global episode index")
    length = property(lambda self: self.record.length, doc="number of frames")
    task = property(lambda self: self.record.task, doc="task name")
    instructions = property(lambda self: list(self.record.instructions), doc="instruction paraphrases")
    keyposes = property(lambda self: np.asarray(self.record.keyposes, dtype=np.int64), doc="keypose frame indices")

    def __len__(self) -> int:
        return self.record.length

    def get(self, name: str, frames: Any = None) -> np.ndarray:
        """Frame arrays are not available from an export: a clear error instead."""
        raise InputError(
            self._where,
            f"is a webdataset export: it holds training samples, not episode arrays "
            f"({name!r}); read the converted dataset for that",
        )

    __getitem__ = get


class ExportedDataset:
    """The manifest, statistics and episode records stored beside an export (no frame access).

    Offers the metadata part of `geomola.data.dataset.Dataset` (path, manifest, statistics,
    camera_names, episodes, episode(i).lang_embedding / task / instructions, len) so model set-up
    code can take either.
    """

    def __init__(self, source: ShardSource):
        self.path = source.base
        self.data = source.index_url or source.urls[0]  # where ShardSamples(self.data, split) finds each split
        manifest = read_url_text(source.beside("manifest.json"))
        if manifest is None:
            raise InputError(source.beside("manifest.json"), "is missing (export with `geomola export webdataset`)")
        self.manifest = Manifest.model_validate_json(manifest)
        episodes = read_url_text(source.beside("episodes.json"))
        self.episodes = [EpisodeRecord.model_validate(e) for e in json.loads(episodes)] if episodes else []
        self.index = source.index or {}
        table = read_url_bytes(source.beside("lang_embeddings.npy"))
        self._lang = None if table is None else np.load(io.BytesIO(table), allow_pickle=False)

    @property
    def statistics(self) -> Statistics:
        """Statistics and bounds computed at conversion."""
        return self.manifest.statistics

    @property
    def camera_names(self) -> list[str]:
        """Names of the stored cameras, in manifest order."""
        return [c.name for c in self.manifest.cameras]

    @property
    def num_episodes(self) -> int:
        """Number of episodes of the source dataset."""
        return len(self.episodes)

    def episode(self, index: int) -> ExportedEpisode:
        """Episode `index`'s record and sentence embedding (no frames)."""
        if not 0 <= index < len(self.episodes):
            raise IndexError(f"episode {index} out of range (the export lists {len(self.episodes)})")
        rec = self.episodes[index]
        lang = None if self._lang is None or not rec.has_lang_embedding else self._lang[index]
        return ExportedEpisode(rec, lang, str(self.path))

    def __len__(self) -> int:
        return len(self.episodes)


def open_export(data: str, index: str | None = None) -> ExportedDataset:
    """The metadata (manifest, statistics, episode records) of the export at `data` (folder or pattern)."""
    return ExportedDataset(resolve_shards(data, "train", index))


@dataclass
class TrainingData:
    """What a trainer trains on: the dataset (or an export's metadata), the train set and the val set (or None)."""

    dataset: Any
    train: TorchDataset
    val: TorchDataset | None
    webdataset: bool


def open_training_data(
    data: str,
    kind: str = "policy",
    *,
    batch_size: int = 1,
    seed: int = 0,
    shuffle_buffer: int = 64,
    samples_per_epoch: int | None = None,
    build_store_sets: Any = None,
) -> TrainingData:
    """Either the random-access datasets of a converted dataset or the shard streams of an export of it.

    data: a converted dataset folder, or an export folder / pattern / URL (see `is_webdataset_path`).
    kind: "pretrain" or "policy" (an export must have been made for the same kind).
    batch_size: per-rank batch (so every worker yields whole batches). build_store_sets(ds) ->
        (train, val): how the trainer builds its map-style sets from a converted dataset.
    """
    if kind not in ("pretrain", "policy"):
        raise ConfigError(f"kind must be 'pretrain' or 'policy', got {kind!r}")
    if not is_webdataset_path(data):
        if build_store_sets is None:
            raise ConfigError("open_training_data: pass build_store_sets(ds) -> (train, val) for a converted dataset")
        ds = open_dataset(data)
        train, val = build_store_sets(ds)
        return TrainingData(ds, train, val, webdataset=False)
    train = ShardSamples(
        data,
        "train",
        batch_size=batch_size,
        shuffle_buffer=shuffle_buffer,
        seed=seed,
        samples_per_epoch=samples_per_epoch,
    )
    made_for = (train.source.index or {}).get("kind")
    if made_for is not None and made_for != kind:
        raise ConfigError(f"{data}: was exported for {made_for!r}, not {kind!r} (re-export with --for {kind})")
    meta = ExportedDataset(train.source)
    val = None
    if "val" in meta.index.get("splits", {}):
        val = ShardSamples(meta.data, "val", batch_size=batch_size, shuffle_buffer=0, resample=False)
    return TrainingData(meta, train, val, webdataset=True)
