"""Training input from webdataset tar shards: split by rank and by DataLoader worker, shuffled, equal per rank.

`ShardSamples` is an IterableDataset over the shards of `geomola export webdataset` (a folder, a
brace pattern such as `/data/wds/train-{000000..000127}.tar`, or URLs webdataset opens, e.g.
`pipe:aws s3 cp s3://bucket/wds/train-{000000..000127}.tar -`). It yields exactly the dicts the
random-access sampler returned at export (same keys, dtypes, shapes), so a model cannot tell.

Splitting, in two levels, re-drawn every epoch from (seed, epoch) alike on every rank:
  1. the shards are permuted and dealt to ranks (rank r takes every world-th shard; with fewer
     shards than ranks, ranks share a shard by taking every m-th sample of it);
  2. a rank's shards are dealt to its DataLoader workers the same way.
So within an epoch no two readers read the same sample. (Without resampling the deal is the same
every epoch, so each rank's share, and `len`, stay fixed.)

Epoch length. With `resample=True` (training) every rank yields exactly `len(self)` samples per
epoch, `ceil(samples_per_epoch / (world * batch)) * batch`, each worker a whole number of batches:
a reader that runs out of its shards starts them again in a new order, one with more stops early.
So every rank takes the same number of optimiser steps and DDP never hangs on an uneven last
shard. With `resample=False` (evaluation, tests) every reader reads its shards exactly once.

The Trainer uses `self.sampler` (an `EpochPosition`) in place of its ResumableSampler: it sets
the epoch and the mid-epoch resume offset, which reach persistent worker processes through a
shared-memory tensor, and each worker then skips the batches it had delivered before.
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset
from torch.utils.data import IterableDataset, get_worker_info

from geomola.data.wds_checks import check_all_shards, check_split_shards, decode_checked, tar_samples
from geomola.data.wds_export import INDEX_NAME, read_index, webdataset
from geomola.errors import ConfigError, InputError
from geomola.schemas.models import EpisodeRecord, Manifest, Statistics

URL_SCHEMES = ("pipe", "http", "https", "s3", "gs", "ais", "hf", "file", "sftp", "scp", "ftps")


def is_webdataset_path(data: str) -> bool:
    """True when `data` names webdataset shards: an export folder, a .tar file, a brace pattern or a URL."""
    text = str(data)
    if urlparse(text).scheme in URL_SCHEMES or ("{" in text and ".." in text and "}" in text):
        return True
    path = Path(text)
    return (path / INDEX_NAME).is_file() or (path.suffix == ".tar" and path.is_file()) or path.name == INDEX_NAME


# --- where the shards are ----------------------------------------------------------------------


@dataclass
class ShardSource:
    """The shard URLs of one split, their sample counts when an index is known, and the export's metadata."""

    urls: list[str]
    counts: list[int] | None
    base: str
    index: dict[str, Any] | None
    index_url: str | None = None
    fields: dict[str, Any] | None = None  # the split's sample fields (dtype, shape) from the index, when recorded

    def beside(self, name: str) -> str:
        """Path or URL of file `name` in the export folder (next to index.json)."""
        if self.index_url is None:
            return _join(self.base, name)
        base, _, suffix = _split_url(self.index_url)
        return _join(base, name, suffix)

    @property
    def total(self) -> int | None:
        """Samples over all shards (None without an index)."""
        return None if self.counts is None else int(sum(self.counts))


def _read_bytes(url: str) -> bytes | None:
    """Contents of a local path or a URL webdataset can open (pipe:, http, ...), or None when unreadable."""
    if urlparse(url).scheme in ("", "file"):
        path = Path(urlparse(url).path if url.startswith("file:") else url)
        return path.read_bytes() if path.is_file() else None
    try:
        with webdataset().gopen(url, "rb") as f:
            data = f.read()
        return data or None
    except Exception:  # noqa: BLE001 -- a missing remote file just means "not there"
        return None


def _read_text(url: str) -> str | None:
    """`_read_bytes` as text."""
    data = _read_bytes(url)
    return None if data is None else data.decode()


def _split_url(url: str) -> tuple[str, str, str]:
    """(base, file name, suffix) of a shard URL: 'pipe:cat /d/x-{0..3}.tar -' -> ('pipe:cat /d', 'x-{0..3}.tar', ' -')."""
    base, tail = url.rsplit("/", 1) if "/" in url else ("", url)
    name, sep, rest = tail.partition(" ")
    return base, name, sep + rest


def _join(base: str, name: str, suffix: str = "") -> str:
    return (f"{base.rstrip('/')}/{name}" if base else name) + suffix


def _index_at(where: str, text: str) -> dict[str, Any]:
    """Parse an index.json text, with an error naming where it came from."""
    try:
        index = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(where, f"is not valid JSON ({exc})") from None
    if not isinstance(index, dict) or not isinstance(index.get("splits"), dict):
        raise InputError(where, "is not an index.json of `geomola export webdataset`")
    return index


def resolve_shards(data: str, split: str = "train", index: str | None = None) -> ShardSource:
    """The shards of `split` of an export, given as its folder, its index.json (path or URL), or a brace
    pattern / URL of shards (counts then come from the index.json beside them, or at `index`, if readable)."""
    text = str(data)
    if Path(text).is_dir():
        text = str(Path(text) / INDEX_NAME)
        if not Path(text).is_file():
            read_index(Path(data))  # raises the clear "not an export" error
    base, name, suffix = _split_url(text)
    if name == INDEX_NAME:
        raw = _read_text(text)
        if raw is None:
            raise InputError(text, "cannot be read")
        idx = _index_at(text, raw)
        if split not in idx["splits"]:
            raise InputError(text, f"has no split {split!r} (it has {sorted(idx['splits'])})")
        shards = check_split_shards(idx, split, text)
        return ShardSource([_join(base, name, suffix) for name, _ in shards], [n for _, n in shards], base,
                           idx, text, _split_fields(idx, split))
    urls = webdataset().shardlists.expand_urls(text)
    if not urls:
        raise InputError(text, "names no shards")
    index_url = index or _join(base, INDEX_NAME, suffix)
    raw = _read_text(index_url)
    idx = None if raw is None else _index_at(index_url, raw)
    if idx is not None and split != "train":
        return resolve_shards(index_url, split)
    counts, fields = None, None
    if idx is not None:
        by_name = check_all_shards(idx, index_url)
        names = [_split_url(u)[1] for u in urls]
        if all(n in by_name for n in names):
            counts = [by_name[n] for n in names]
            splits = {n.rsplit("-", 1)[0] for n in names}  # checked index names: SPLIT-NNNNNN.tar
            fields = _split_fields(idx, splits.pop()) if len(splits) == 1 else None
    return ShardSource(urls, counts, base, idx, index_url if idx is not None else None, fields)


def _split_fields(index: dict[str, Any], split: str) -> dict[str, Any] | None:
    """The sample fields the index records for `split` (None for exports made before they were recorded)."""
    entry = index["splits"].get(split)
    return entry.get("fields") if isinstance(entry, dict) else None


# --- who reads what ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Unit:
    """Part of one shard a reader takes: the samples at positions p with p % every == offset."""

    url: str
    count: int | None
    every: int = 1
    offset: int = 0

    def size(self) -> int | None:
        """Number of samples of this part (None when the shard's count is unknown)."""
        return None if self.count is None else len(range(self.offset, self.count, self.every))


def deal(units: Sequence[Unit], n: int, k: int) -> list[Unit]:
    """Reader k's share of `units` among n readers: whole units when there are enough, else every m-th sample."""
    if not units:
        return []
    if len(units) >= n:
        return list(units[k::n])
    u = units[k % len(units)]
    m = len(range(k % len(units), n, len(units)))
    return [Unit(u.url, u.count, u.every * m, u.offset + u.every * (k // len(units)))]


def _seed(*parts: int) -> np.random.Generator:
    return np.random.default_rng([int(p) for p in parts])


def rank_units(source: ShardSource, epoch: int, rank: int, world: int, seed: int, permute: bool = True) -> list[Unit]:
    """This rank's units for `epoch`: the shards permuted by (seed, epoch), then dealt to ranks."""
    counts = source.counts or [None] * len(source.urls)
    units = [Unit(u, c) for u, c in zip(source.urls, counts)]
    if permute:
        units = [units[i] for i in _seed(seed, epoch).permutation(len(units))]
    return deal(units, world, rank)


def _known_empty(units: Sequence[Unit]) -> bool:
    """True when the units' sample counts are known and add up to nothing."""
    return all(u.size() == 0 for u in units)


# --- the shared epoch / resume position --------------------------------------------------------


class EpochPosition:
    """The epoch and mid-epoch offset of a ShardSamples stream, shared with its worker processes.

    Has the interface of ResumableSampler the Trainer uses: epoch, start, num_samples,
    set_epoch, state_dict(consumed), load_state_dict.
    """

    def __init__(self, num_samples: int, seed: int, world_size: int, batch_size: int):
        self.num_samples, self.seed, self.world_size, self.batch_size = num_samples, seed, world_size, batch_size
        self._state = torch.zeros(2, dtype=torch.int64)
        self._resumed = False  # main process only: a load_state_dict offset not yet used
        try:
            self._state.share_memory_()
        except (RuntimeError, OSError):  # no shared memory: fine unless workers are persistent
            pass

    @property
    def epoch(self) -> int:
        """The current epoch."""
        return int(self._state[0])

    @property
    def start(self) -> int:
        """Samples of this epoch (per rank) already consumed: the next iteration skips them."""
        return int(self._state[1])

    def set_epoch(self, epoch: int) -> None:
        """Move to `epoch` from its beginning; right after `load_state_dict` of that epoch, keep the resumed offset
        (once: a stream reused by a later Trainer starts its epochs from the beginning)."""
        if int(epoch) != self.epoch or not self._resumed:
            self._state[0], self._state[1] = int(epoch), 0
        self._resumed = False

    def state_dict(self, consumed: int | None = None) -> dict[str, Any]:
        """Position to resume from: `consumed` samples of this epoch were used on this rank."""
        offset = self.start if consumed is None else int(consumed)
        if not 0 <= offset <= self.num_samples:
            raise ValueError(f"consumed={offset} outside 0..{self.num_samples}")
        return {"epoch": self.epoch, "offset": offset, "seed": self.seed, "dataset_len": self.num_samples,
                "world_size": self.world_size, "shuffle": True, "batch_size": self.batch_size}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Resume at a saved position; a finished epoch resumes at the start of the next one."""
        for key in ("seed", "dataset_len", "world_size", "batch_size"):
            mine = self.num_samples if key == "dataset_len" else getattr(self, key)
            if key in state and state[key] != mine:
                raise ValueError(f"data position was saved with {key}={state[key]!r}, this stream has {mine!r}")
        epoch, offset = int(state["epoch"]), int(state["offset"])
        if offset >= self.num_samples:
            epoch, offset = epoch + 1, 0
        self._state[0], self._state[1] = epoch, offset
        self._resumed = True


# --- the dataset -------------------------------------------------------------------------------


def _dist_env(rank: int | None, world_size: int | None) -> tuple[int, int]:
    """Rank and world size: given, else the process group's, else torchrun's environment, else (0, 1)."""
    ready = torch.distributed.is_available() and torch.distributed.is_initialized()
    if rank is None:
        rank = torch.distributed.get_rank() if ready else int(os.environ.get("RANK", 0))
    if world_size is None:
        world_size = torch.distributed.get_world_size() if ready else int(os.environ.get("WORLD_SIZE", 1))
    if world_size < 1 or not 0 <= rank < world_size:
        raise ValueError(f"invalid rank {rank} for world size {world_size}")
    return rank, world_size


class ShardSamples(IterableDataset):
    """Decoded samples from webdataset shards, split by rank and worker, shuffled, of fixed length per rank.

    data: an export folder, a brace pattern or URL (see module doc); split: "train" or "val" of a folder.
    batch_size: the per-rank batch the DataLoader makes (each worker yields whole batches).
    shuffle_buffer: samples held (encoded) for shuffling, 0 for stream order; it costs buffer x sample
        bytes of memory per worker, and a small one suffices: the export wrote samples in random order
        and the shards are dealt in a new order every epoch. resample: fixed epoch length (training).
    samples_per_epoch: total over all ranks (default: all samples of the split; needed without an index).
    transform: optional `transform(sample, index, epoch) -> sample` run after decoding (index: the
        sample's index in the exported sampler), e.g. `geomola.data.wds_augment.KeyposeAugment`.
    """

    def __init__(
        self, data: str, split: str = "train", *, batch_size: int = 1, shuffle_buffer: int = 64, seed: int = 0,
        resample: bool = True, samples_per_epoch: int | None = None, index: str | None = None,
        rank: int | None = None, world_size: int | None = None, transform: Callable[..., dict] | None = None,
    ):
        super().__init__()
        self.transform = transform
        if batch_size < 1 or shuffle_buffer < 0:
            raise ConfigError(f"batch_size ({batch_size}) must be >= 1 and shuffle_buffer ({shuffle_buffer}) >= 0")
        self.source = resolve_shards(data, split, index)
        self.batch_size, self.shuffle_buffer, self.seed, self.resample = batch_size, shuffle_buffer, seed, resample
        self.rank, self.world_size = _dist_env(rank, world_size)
        total = samples_per_epoch if samples_per_epoch is not None else self.source.total
        if resample and total is None:
            raise ConfigError(f"{data}: no {INDEX_NAME} found beside the shards, so the epoch length is unknown; "
                              "pass samples_per_epoch (or index=)")
        self.samples_per_epoch = total
        steps = math.ceil(total / (self.world_size * batch_size)) if total else 0
        self.sampler = EpochPosition(steps * batch_size, seed, self.world_size, batch_size)

    def __len__(self) -> int:
        """Samples this rank yields per epoch (exact when resampling; this rank's share of the shards otherwise)."""
        if self.resample:
            return self.sampler.num_samples
        sizes = [u.size() for u in rank_units(self.source, 0, self.rank, self.world_size, self.seed, permute=False)]
        if any(s is None for s in sizes):
            raise TypeError("the length of this stream is unknown: its shards have no index")
        return int(sum(sizes))

    @property
    def steps_per_epoch(self) -> int:
        """Batches per rank and epoch when resampling."""
        return self.sampler.num_samples // self.batch_size

    def set_epoch(self, epoch: int) -> None:
        """Start `epoch` (new shard deal and shuffle) from its beginning."""
        self.sampler.set_epoch(epoch)

    def head(self, n: int) -> SampleList:
        """The split's first n samples in shard order, alike on every rank, as a map-style dataset.

        The export wrote samples in a seeded random order, so this is a random subset: for
        evaluation code that indexes samples (metrics on a few hundred windows, calibration).
        """
        items: list[dict[str, Any]] = []
        for url in self.source.urls:
            for raw in tar_samples(url):
                if len(items) >= n:
                    return SampleList(items)
                items.append(decode_checked(raw, self.source.fields))
        return SampleList(items)

    def reader_units(self, epoch: int, worker: int, n_workers: int) -> list[Unit]:
        """The units worker `worker` of `n_workers` on this rank reads in `epoch`."""
        mine = rank_units(self.source, epoch, self.rank, self.world_size, self.seed, permute=self.resample)
        units = deal(mine, n_workers, worker)
        if self.resample and _known_empty(units):  # tiny shards shared by many readers: resample wider
            units = mine if not _known_empty(mine) else rank_units(self.source, epoch, 0, 1, self.seed)
        return units

    def _raw(self, units: list[Unit], epoch: int, worker: int) -> Iterator[dict[str, Any]]:
        """Undecoded samples of `units`: once, or (resampling) over and over in a new order each pass."""
        for cycle in range(1 << 62):
            order = list(units)
            if self.resample and cycle:
                order = [units[i] for i in _seed(self.seed, epoch, self.rank, worker, cycle).permutation(len(units))]
            seen = 0
            for unit in order:
                samples = tar_samples(unit.url, unit.count)
                for p, raw in enumerate(samples):
                    if p % unit.every == unit.offset:
                        seen += 1
                        yield raw
            if not self.resample:
                return
            if not seen:
                raise InputError(units[0].url, "yielded no samples (empty shards?)")

    def __iter__(self) -> Iterator[dict[str, Any]]:
        info = get_worker_info()
        return self.iter_reader(*((0, 1) if info is None else (info.id, info.num_workers)))

    def iter_reader(self, worker: int, n_workers: int) -> Iterator[dict[str, Any]]:
        """The samples DataLoader worker `worker` of `n_workers` yields on this rank in the current epoch.

        Reader r of an epoch yields its batches r, r + n, r + 2n, ... of the rank's batch sequence
        (the DataLoader takes batches from its workers in turn). After `consumed` = c batches, the
        loader starts again at worker 0, so worker w then plays reader (w + c) % n and skips the
        batches that reader had delivered: the resumed sequence is the rest of the original one.
        """
        epoch, done = self.sampler.epoch, self.sampler.start // self.batch_size
        reader = (worker + done) % n_workers if self.resample else worker
        stream: Iterator[dict[str, Any]] = self._raw(self.reader_units(epoch, reader, n_workers), epoch, reader)
        if self.shuffle_buffer > 1:
            rng_seed = int(_seed(self.seed, epoch, self.rank, reader).integers(1 << 62))
            stream = webdataset().shuffle(self.shuffle_buffer, initial=self.shuffle_buffer, seed=rng_seed)(stream)
        quota, skip = None, 0
        if self.resample:
            steps = self.steps_per_epoch
            quota = (steps // n_workers + (reader < steps % n_workers)) * self.batch_size
            skip = len(range(reader, done, n_workers)) * self.batch_size
        for i, raw in enumerate(stream):
            if quota is not None and i >= quota:
                break
            if i >= skip:
                item = decode_checked(raw, self.source.fields)
                yield item if self.transform is None else self.transform(item, int(raw["__key__"]), epoch)


class SampleList(TorchDataset):
    """A map-style dataset over decoded samples held in memory."""

    def __init__(self, items: list[dict[str, Any]]):
        self.items = items

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.items[index]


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
        raise InputError(self._where, f"is a webdataset export: it holds training samples, not episode arrays "
                                      f"({name!r}); read the converted dataset for that")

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
        manifest = _read_text(source.beside("manifest.json"))
        if manifest is None:
            raise InputError(source.beside("manifest.json"), "is missing (export with `geomola export webdataset`)")
        self.manifest = Manifest.model_validate_json(manifest)
        episodes = _read_text(source.beside("episodes.json"))
        self.episodes = [EpisodeRecord.model_validate(e) for e in json.loads(episodes)] if episodes else []
        self.index = source.index or {}
        table = _read_bytes(source.beside("lang_embeddings.npy"))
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
    data: str, kind: str = "policy", *, batch_size: int = 1, seed: int = 0, shuffle_buffer: int = 64,
    samples_per_epoch: int | None = None, build_store_sets: Any = None,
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
        from geomola.data.dataset import open_dataset

        if build_store_sets is None:
            raise ConfigError("open_training_data: pass build_store_sets(ds) -> (train, val) for a converted dataset")
        ds = open_dataset(data)
        train, val = build_store_sets(ds)
        return TrainingData(ds, train, val, webdataset=False)
    train = ShardSamples(data, "train", batch_size=batch_size, shuffle_buffer=shuffle_buffer, seed=seed,
                         samples_per_epoch=samples_per_epoch)
    made_for = (train.source.index or {}).get("kind")
    if made_for is not None and made_for != kind:
        raise ConfigError(f"{data}: was exported for {made_for!r}, not {kind!r} (re-export with --for {kind})")
    meta = ExportedDataset(train.source)
    val = None
    if "val" in meta.index.get("splits", {}):
        val = ShardSamples(meta.data, "val", batch_size=batch_size, shuffle_buffer=0, resample=False)
    return TrainingData(meta, train, val, webdataset=True)
