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

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset
from torch.utils.data import IterableDataset, get_worker_info

from geomola.data.dist_env import rank_and_world
from geomola.data.wds_checks import decode_checked, tar_samples
from geomola.data.wds_codec import webdataset
from geomola.data.wds_export import INDEX_NAME
from geomola.data.wds_shards import ShardSource, resolve_shards
from geomola.errors import ConfigError, InputError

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
        return {
            "epoch": self.epoch,
            "offset": offset,
            "seed": self.seed,
            "dataset_len": self.num_samples,
            "world_size": self.world_size,
            "shuffle": True,
            "batch_size": self.batch_size,
        }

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
        self,
        data: str,
        split: str = "train",
        *,
        batch_size: int = 1,
        shuffle_buffer: int = 64,
        seed: int = 0,
        resample: bool = True,
        samples_per_epoch: int | None = None,
        index: str | None = None,
        rank: int | None = None,
        world_size: int | None = None,
        transform: Callable[..., dict] | None = None,
    ):
        super().__init__()
        self.transform = transform
        if batch_size < 1 or shuffle_buffer < 0:
            raise ConfigError(f"batch_size ({batch_size}) must be >= 1 and shuffle_buffer ({shuffle_buffer}) >= 0")
        self.source = resolve_shards(data, split, index)
        self.batch_size, self.shuffle_buffer, self.seed, self.resample = batch_size, shuffle_buffer, seed, resample
        self.rank, self.world_size = rank_and_world(rank, world_size)
        total = samples_per_epoch if samples_per_epoch is not None else self.source.total
        if resample and total is None:
            raise ConfigError(
                f"{data}: no {INDEX_NAME} found beside the shards, so the epoch length is unknown; "
                "pass samples_per_epoch (or index=)"
            )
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
