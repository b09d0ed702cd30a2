"""Deterministic, DDP-splitting, mid-epoch-resumable sampling, and the seeded train/val episode split."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from torch.utils.data import Sampler

from geomola.data.dist_env import rank_and_world
from geomola.errors import ConfigError


class ResumableSampler(Sampler[int]):
    """Seeded per-epoch permutation (seed + epoch), split evenly across ranks, resumable mid-epoch.

    Every rank gets `num_samples` indices: the permutation is padded by wrapping around
    (`drop_last=False`) or truncated (`drop_last=True`) to a multiple of the world size, then
    rank r takes positions r, r + world_size, ... Equal counts mean no rank waits forever in DDP.

    `state_dict(consumed)` records (epoch, offset); after `load_state_dict` the next iteration
    yields exactly the indices that were not yet consumed in that epoch. With DataLoader workers
    the loader prefetches ahead of the model, so pass `consumed` (indices the training actually
    used this epoch, counted from the epoch's start) rather than relying on the sampler's own count.
    """

    def __init__(
        self,
        dataset_len: int,
        shuffle: bool = True,
        seed: int = 0,
        rank: int | None = None,
        world_size: int | None = None,
        drop_last: bool = False,
    ):
        if dataset_len < 1:
            raise ValueError("ResumableSampler needs a non-empty dataset")
        self.dataset_len = int(dataset_len)
        self.shuffle = shuffle
        self.seed = int(seed)
        self.rank, self.world_size = rank_and_world(rank, world_size)
        self.drop_last = drop_last
        if drop_last and dataset_len < self.world_size:
            raise ValueError(f"drop_last with {dataset_len} samples leaves nothing for {self.world_size} ranks")
        per_rank = dataset_len // self.world_size if drop_last else math.ceil(dataset_len / self.world_size)
        self.num_samples = per_rank
        self.total_size = per_rank * self.world_size
        self.epoch = 0
        self.start = 0  # offset (into this rank's share) where the next iteration begins
        self._iter_start = 0
        self._yielded = 0

    def set_epoch(self, epoch: int) -> None:
        """Move to `epoch` (from its beginning); a no-op when already there, so a resumed offset survives."""
        if epoch != self.epoch:
            self.epoch = int(epoch)
            self.start = 0

    def epoch_indices(self, epoch: int | None = None) -> np.ndarray:
        """This rank's full index list for `epoch` (default: the current one)."""
        epoch = self.epoch if epoch is None else epoch
        if self.shuffle:
            gen = torch.Generator().manual_seed(self.seed + epoch)
            order = torch.randperm(self.dataset_len, generator=gen).numpy()
        else:
            order = np.arange(self.dataset_len)
        if self.total_size > self.dataset_len:
            order = np.resize(order, self.total_size)  # wraps around, repeating from the start
        order = order[: self.total_size]
        return order[self.rank :: self.world_size].astype(np.int64)

    def __iter__(self) -> Iterator[int]:
        indices = self.epoch_indices()[self.start :]
        self._iter_start, self._yielded = self.start, 0
        self.start = 0  # a later full iteration of this epoch starts over
        for i in indices:
            self._yielded += 1
            yield int(i)

    def __len__(self) -> int:
        return self.num_samples - self.start

    def state_dict(self, consumed: int | None = None) -> dict[str, Any]:
        """Position to resume from: `consumed` indices of this epoch were used (default: as many as yielded)."""
        offset = self._iter_start + self._yielded if consumed is None else int(consumed)
        if not 0 <= offset <= self.num_samples:
            raise ValueError(f"consumed={offset} outside 0..{self.num_samples}")
        return {
            "epoch": self.epoch,
            "offset": offset,
            "seed": self.seed,
            "dataset_len": self.dataset_len,
            "world_size": self.world_size,
            "shuffle": self.shuffle,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Resume at a saved position; a finished epoch resumes at the start of the next one."""
        for key in ("seed", "dataset_len", "shuffle"):
            if key in state and state[key] != getattr(self, key):
                raise ValueError(f"sampler state has {key}={state[key]!r}, this sampler has {getattr(self, key)!r}")
        if state.get("world_size", self.world_size) != self.world_size:
            raise ValueError(
                f"sampler state was saved with world size {state['world_size']}, resuming with {self.world_size}"
            )
        self.epoch, self.start = int(state["epoch"]), int(state["offset"])
        if self.start >= self.num_samples:
            self.epoch, self.start = self.epoch + 1, 0
        self._iter_start, self._yielded = self.start, 0


def split_episodes(n_episodes: int, val: float, seed: int = 0) -> tuple[list[int], list[int]]:
    """Seeded held-out split of episode indices: `val` < 1 is a fraction, >= 1 a count; both sorted.

    A fraction > 0 holds out at least one episode while leaving at least one for training
    (a single episode cannot be split: val is then empty). A count must leave a training episode.
    """
    if n_episodes < 1:
        raise ConfigError("split_episodes needs at least one episode")
    if val < 0:
        raise ConfigError(f"val must be >= 0, got {val}")
    if val < 1:
        n_val = 0 if val == 0 else min(max(1, round(n_episodes * val)), n_episodes - 1)
    else:
        if val != int(val):
            raise ConfigError(f"a validation count must be whole, got {val}")
        n_val = int(val)
        if n_val >= n_episodes:
            raise ConfigError(f"cannot hold out {n_val} of {n_episodes} episodes and still train")
    order = np.random.default_rng(seed).permutation(n_episodes)
    return sorted(int(i) for i in order[n_val:]), sorted(int(i) for i in order[:n_val])
