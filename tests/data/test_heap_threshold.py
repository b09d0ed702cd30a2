"""The converter's mmap-threshold pin holds only while it converts: after it, a 16 MiB buffer comes
from the heap again (pinned, every such buffer is its own mapping: page faults and munmap each time,
which once made a training run in the same process spend half its time in the kernel).

Checked in a fresh interpreter: glibc serves a request from a free heap chunk when one is large
enough, whatever the threshold, so the heap a long test session leaves behind would hide the pin."""

from __future__ import annotations

import subprocess
import sys

PROBE = r"""
import ctypes, ctypes.util
from geomola.data.memory import heap_fragmentation_limited

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
if not hasattr(libc, "mallinfo2"):
    print("skip")
    raise SystemExit
libc.mallinfo2.restype = MallInfo2
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]

def mapped_while_held(size):
    before = libc.mallinfo2().hblks
    ptr = libc.malloc(size)
    during = libc.mallinfo2().hblks
    libc.free(ptr)
    return during - before

out = []
with heap_fragmentation_limited() as ok:
    out.append(ok)
    out.append(mapped_while_held(16 << 20))
    with heap_fragmentation_limited():  # nested: the outer block still pins after the inner ends
        pass
    out.append(mapped_while_held(16 << 20))
out.append(mapped_while_held(16 << 20))
out.append(mapped_while_held(64 << 20))  # above 32 MiB: its own mapping still
print(*out)
"""


def test_pin_holds_inside_the_block_and_is_released_after():
    import pytest

    result = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120, check=True)
    words = result.stdout.split()
    if words == ["skip"]:
        pytest.skip("needs glibc >= 2.33 (mallinfo2)")
    if words[0] == "False":
        pytest.skip("libc has no mallopt")
    # pinned: a 16 MiB buffer is its own mapping, also after a nested block; released: from the heap
    assert words == ["True", "1", "1", "0", "1"], result.stdout
