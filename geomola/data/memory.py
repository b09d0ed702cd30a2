"""Keep long streaming jobs at flat memory under glibc, and give the heap back to what follows.

glibc raises its mmap threshold after large frees, so the multi-megabyte frame buffers of a
converter end up on the heap and fragment it: peak RSS then grows with the number of episodes
(measured: 380 -> 670 MB for 10 -> 40 CALVIN episodes in one shard). Pinning the threshold keeps
every large buffer in its own mapping, returned to the system when freed.

The pin must not outlive the conversion: every allocation above 128 KiB then costs an mmap, page
faults on first touch and an munmap, and a training run in the same process (the demo, the
benchmarks, a notebook) spent half its time in the kernel (the real-sample pretraining test: 17
min with 9 min of system time). `heap_fragmentation_limited` pins for a block and then sets what
glibc's own adjustment grows to (32 MiB, trim at twice that).
"""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Iterator
from contextlib import contextmanager

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
_PINNED_BYTES = 128 * 1024
_RELEASED_BYTES = 32 * 1024 * 1024  # glibc's DEFAULT_MMAP_THRESHOLD_MAX on 64-bit
_depth = 0


def _libc() -> ctypes.CDLL | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt  # noqa: B018 - absent outside glibc
    except (OSError, AttributeError):
        return None
    return libc


def _mallopt(option: int, value: int) -> bool:
    libc = _libc()
    return bool(libc is not None and libc.mallopt(option, value))


@contextmanager
def heap_fragmentation_limited() -> Iterator[bool]:
    """Within the block every large buffer gets its own mapping (flat RSS however many episodes
    stream through; forked workers inherit it); after it, large thresholds again. Yields whether
    libc has mallopt. Nested blocks restore only when the outermost ends."""
    global _depth
    ok = _mallopt(_M_MMAP_THRESHOLD, _PINNED_BYTES)
    _depth += 1
    try:
        yield ok
    finally:
        _depth -= 1
        if ok and _depth == 0:
            _mallopt(_M_MMAP_THRESHOLD, _RELEASED_BYTES)
            _mallopt(_M_TRIM_THRESHOLD, 2 * _RELEASED_BYTES)
