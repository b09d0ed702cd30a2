"""DDP set-up from torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK) and small collective helpers.

Every helper also works in a plain single process (no process group): reductions are then no-ops.
"""

from __future__ import annotations

import gc
import os
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from geomola.data.dist_env import is_distributed, is_main, local_rank, rank, world_size

__all__ = ["is_distributed", "is_main", "local_rank", "rank", "world_size"]  # re-exported beside the collectives


def resolve_device(name: str = "auto") -> torch.device:
    """The device for this process: 'auto' is cuda:LOCAL_RANK when CUDA is available, else cpu."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        return torch.device("cuda", local_rank())
    return torch.device(name)


def init_distributed(device: str = "auto", timeout_s: float = 1800) -> torch.device:
    """Join the process group torchrun describes (nccl on CUDA, gloo on CPU); returns this process's device.

    Without WORLD_SIZE > 1 in the environment it does nothing but pick the device.
    """
    dev = resolve_device(device)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if int(os.environ.get("WORLD_SIZE", 1)) > 1 and not is_distributed():
        backend = "nccl" if dev.type == "cuda" else "gloo"
        dist.init_process_group(
            backend=backend, timeout=timedelta(seconds=timeout_s), device_id=dev if dev.type == "cuda" else None
        )
    return dev


def cleanup() -> None:
    """Leave the process group (safe to call when there is none).

    Waits for every rank first: gloo aborts a process whose peer tears the group down mid-exchange.
    """
    if is_distributed():
        gc.collect()  # release DDP reducers that still hold the group before it goes
        dist.barrier()
        dist.destroy_process_group()


def barrier() -> None:
    """Wait for every rank."""
    if is_distributed():
        dist.barrier()


def all_reduce_sum(tensor: torch.Tensor) -> torch.Tensor:
    """Sum `tensor` over ranks in place and return it (e.g. code-usage counts)."""
    if is_distributed():
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
    return tensor


def all_reduce_mean(tensor: torch.Tensor) -> torch.Tensor:
    """Average `tensor` over ranks in place and return it."""
    if is_distributed():
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
        tensor /= world_size()
    return tensor


def broadcast_(tensor: torch.Tensor, src: int = 0) -> torch.Tensor:
    """Overwrite `tensor` on every rank with rank `src`'s value (e.g. after replacing codes on rank 0)."""
    if is_distributed():
        dist.broadcast(tensor, src=src)
    return tensor


def all_gather_object(obj: Any) -> list[Any]:
    """Every rank's `obj`, in rank order (a one-element list without a process group)."""
    if not is_distributed():
        return [obj]
    out: list[Any] = [None] * world_size()
    dist.all_gather_object(out, obj)
    return out


def wrap_ddp(module: nn.Module, device: torch.device, find_unused_parameters: bool = False) -> nn.Module:
    """`module` wrapped in DistributedDataParallel when world size > 1 (itself otherwise)."""
    if not is_distributed() or world_size() == 1:
        return module
    if not any(p.requires_grad for p in module.parameters()):
        return module
    ids = [device.index] if device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(module, device_ids=ids, find_unused_parameters=find_unused_parameters)


def unwrap(module: nn.Module) -> nn.Module:
    """The module inside a DDP wrapper (itself otherwise)."""
    return module.module if isinstance(module, nn.parallel.DistributedDataParallel) else module
