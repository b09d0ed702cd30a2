"""Keep long streaming jobs at flat memory under glibc.

glibc raises its mmap threshold after large frees, so the multi-megabyte frame buffers of a
converter end up on the heap and fragment it: peak RSS then grows with the number of episodes
(measured: 380 -> 670 MB for 10 -> 40 CALVIN episodes in one shard). Pinning the threshold keeps
every large buffer in its own mapping, returned to the system when freed.
"""

from __future__ import annotations

import ctypes
import ctypes.util

_M_MMAP_THRESHOLD = -3
_THRESHOLD_BYTES = 128 * 1024
_done = False


def limit_heap_fragmentation() -> bool:
    """Pin glibc's mmap threshold (once per process); False where libc has no mallopt."""
    global _done
    if _done:
        return True
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        _done = bool(libc.mallopt(_M_MMAP_THRESHOLD, _THRESHOLD_BYTES))
    except (OSError, AttributeError):
        return False
    return _done
