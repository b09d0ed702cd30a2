"""The converter's mmap-threshold pin holds only while it converts: after it, a 1 MiB buffer comes
from the heap again (pinned, every such buffer is its own mapping: page faults and munmap each time,
which once made a training run in the same process spend half its time in the kernel)."""

from __future__ import annotations

import ctypes
import ctypes.util

import pytest

from geomola.data.memory import heap_fragmentation_limited


class _MallInfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in (
            "arena",
            "ordblks",
            "smblks",
            "hblks",
            "hblkhd",
            "usmblks",
            "fsmblks",
            "uordblks",
            "fordblks",
            "keepcost",
        )
    ]


def _libc():
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    if not hasattr(libc, "mallinfo2"):
        pytest.skip("needs glibc >= 2.33 (mallinfo2)")
    libc.mallinfo2.restype = _MallInfo2
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    return libc


def _mapped_blocks_while_holding(libc, size: int) -> int:
    """How many more mmapped chunks glibc holds while one buffer of `size` bytes is allocated."""
    before = libc.mallinfo2().hblks
    ptr = libc.malloc(size)
    during = libc.mallinfo2().hblks
    libc.free(ptr)
    return during - before


def test_pin_holds_inside_the_block_and_is_released_after():
    libc = _libc()
    with heap_fragmentation_limited() as ok:
        if not ok:
            pytest.skip("libc has no mallopt")
        assert _mapped_blocks_while_holding(libc, 1 << 20) == 1
        with heap_fragmentation_limited():  # nested: the outer block still pins after the inner ends
            pass
        assert _mapped_blocks_while_holding(libc, 1 << 20) == 1
    assert _mapped_blocks_while_holding(libc, 1 << 20) == 0
    assert _mapped_blocks_while_holding(libc, 64 << 20) == 1  # above 32 MiB: still its own mapping
