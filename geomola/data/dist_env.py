"""Which process this is under torchrun (RANK, WORLD_SIZE, LOCAL_RANK): the one set of rank/world
helpers every layer reads, with or without an initialised process group."""

from __future__ import annotations

import os

import torch.distributed as dist


def is_distributed() -> bool:
    """True inside an initialised process group."""
    return dist.is_available() and dist.is_initialized()


def rank() -> int:
    """Global rank (0 without a process group)."""
    return dist.get_rank() if is_distributed() else int(os.environ.get("RANK", 0))


def world_size() -> int:
    """Number of processes (1 without a process group)."""
    return dist.get_world_size() if is_distributed() else int(os.environ.get("WORLD_SIZE", 1))


def local_rank() -> int:
    """Rank on this node, which picks the GPU."""
    return int(os.environ.get("LOCAL_RANK", 0))


def is_main() -> bool:
    """True on the process that writes files and prints (rank 0)."""
    return rank() == 0


def rank_and_world(rank_: int | None = None, world: int | None = None) -> tuple[int, int]:
    """Rank and world size: given, else this process's; ValueError for an impossible pair."""
    r = rank() if rank_ is None else rank_
    w = world_size() if world is None else world
    if w < 1 or not 0 <= r < w:
        raise ValueError(f"invalid rank {r} for world size {w}")
    return r, w
