"""A tiny numpy/torch shim so each geometry formula is written once for both array kinds."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


def is_torch(x: Any) -> bool:
    """True when x is a torch tensor (the shim then dispatches to torch)."""
    return isinstance(x, torch.Tensor)


class _NumpyOps:
    """The operations the geometry formulas need, spelled for numpy."""

    pi = np.pi

    @staticmethod
    def stack(xs, axis: int = -1):
        return np.stack(xs, axis=axis)

    @staticmethod
    def cat(xs, axis: int = -1):
        return np.concatenate(xs, axis=axis)

    @staticmethod
    def norm(x, axis: int = -1, keepdims: bool = False):
        return np.linalg.norm(x, axis=axis, keepdims=keepdims)

    @staticmethod
    def sum(x, axis: int = -1, keepdims: bool = False):
        return np.sum(x, axis=axis, keepdims=keepdims)

    @staticmethod
    def cross(a, b):
        return np.cross(a, b, axis=-1)

    @staticmethod
    def argmax(x, axis: int = -1):
        return np.argmax(x, axis=axis)

    @staticmethod
    def take_along(x, idx, axis: int):
        return np.take_along_axis(x, idx, axis=axis)

    @staticmethod
    def amax(x, axis):
        return np.max(x, axis=axis)

    @staticmethod
    def clip(x, lo, hi):
        return np.clip(x, lo, hi)

    @staticmethod
    def eye_like(x, n: int):
        return np.eye(n, dtype=x.dtype)

    sqrt = staticmethod(np.sqrt)
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    arcsin = staticmethod(np.arcsin)
    arctan2 = staticmethod(np.arctan2)
    abs = staticmethod(np.abs)
    where = staticmethod(np.where)
    isfinite = staticmethod(np.isfinite)
    einsum = staticmethod(np.einsum)
    zeros_like = staticmethod(np.zeros_like)
    ones_like = staticmethod(np.ones_like)
    det = staticmethod(np.linalg.det)
    inv = staticmethod(np.linalg.inv)


class _TorchOps:
    """The operations the geometry formulas need, spelled for torch."""

    pi = float(np.pi)

    @staticmethod
    def stack(xs, axis: int = -1):
        return torch.stack(list(xs), dim=axis)

    @staticmethod
    def cat(xs, axis: int = -1):
        return torch.cat(list(xs), dim=axis)

    @staticmethod
    def norm(x, axis: int = -1, keepdims: bool = False):
        return torch.linalg.vector_norm(x, dim=axis, keepdim=keepdims)

    @staticmethod
    def sum(x, axis: int = -1, keepdims: bool = False):
        return torch.sum(x, dim=axis, keepdim=keepdims)

    @staticmethod
    def cross(a, b):
        a, b = torch.broadcast_tensors(a, b)
        return torch.linalg.cross(a, b, dim=-1)

    @staticmethod
    def argmax(x, axis: int = -1):
        return torch.argmax(x, dim=axis)

    @staticmethod
    def take_along(x, idx, axis: int):
        return torch.take_along_dim(x, idx, dim=axis)

    @staticmethod
    def amax(x, axis):
        return torch.amax(x, dim=axis)

    @staticmethod
    def clip(x, lo, hi):
        return torch.clamp(x, lo, hi)

    @staticmethod
    def eye_like(x, n: int):
        return torch.eye(n, dtype=x.dtype, device=x.device)

    @staticmethod
    def where(cond, a, b):
        return torch.where(cond, a, b)

    sqrt = staticmethod(torch.sqrt)
    sin = staticmethod(torch.sin)
    cos = staticmethod(torch.cos)
    arcsin = staticmethod(torch.asin)
    arctan2 = staticmethod(torch.atan2)
    abs = staticmethod(torch.abs)
    isfinite = staticmethod(torch.isfinite)
    einsum = staticmethod(torch.einsum)
    zeros_like = staticmethod(torch.zeros_like)
    ones_like = staticmethod(torch.ones_like)
    det = staticmethod(torch.linalg.det)
    inv = staticmethod(torch.linalg.inv)


NP = _NumpyOps()
TORCH = _TorchOps()


def ops(x: Any):
    """The shim matching x's array kind (torch for tensors, numpy otherwise)."""
    return TORCH if is_torch(x) else NP


def as_float(x: Any) -> Any:
    """x unchanged if it is a floating tensor, else a float64 numpy array (or float32 tensor)."""
    if is_torch(x):
        return x if x.is_floating_point() else x.to(torch.float32)
    arr = np.asarray(x)
    return arr if arr.dtype in (np.float32, np.float64) else arr.astype(np.float64)


def as_float64_np(x: Any) -> np.ndarray:
    """x as a float64 numpy array (tensors are detached and moved to the CPU)."""
    if is_torch(x):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def as_tensor(x: Any, like: torch.Tensor | None = None) -> torch.Tensor:
    """x as a floating tensor; matches like's dtype and device when given."""
    if like is not None:
        return torch.as_tensor(x, dtype=like.dtype, device=like.device)
    t = torch.as_tensor(x)
    return t if t.is_floating_point() else t.to(torch.float32)


def like(value: Any, ref: Any) -> Any:
    """value converted to ref's array kind (and for tensors, its dtype and device)."""
    if is_torch(ref):
        return torch.as_tensor(value, dtype=ref.dtype, device=ref.device)
    return np.asarray(value, dtype=ref.dtype)


def check_tail(x: Any, tail: tuple[int, ...], name: str) -> None:
    """Raise ValueError naming the argument when x's trailing shape is not tail."""
    shape = tuple(x.shape)
    if len(shape) < len(tail) or shape[len(shape) - len(tail) :] != tail:
        want = "(..., " + ", ".join(str(t) for t in tail) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {shape}")
