"""Peak resident memory of one phase of a benchmark (Linux): the process's high-water mark is reset to its
current resident size before the phase and read after it, so the figure is what the phase itself added.

torch's CPU tensors come from the C allocator (no caching allocator, unlike CUDA), so resident memory is
what they occupy. Before the reset glibc's `malloc_trim` hands freed heap pages back, or a phase reusing
them would show as adding nothing. Where /proc/self/clear_refs cannot be written, `reset_peak` says so
and the peak is the process's whole-life one.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from pathlib import Path

STATUS = Path("/proc/self/status")
CLEAR_REFS = Path("/proc/self/clear_refs")


def _status_mb(field: str) -> float | None:
    """A 'VmRSS:  123 kB'-style field of /proc/self/status in MB, None where there is none."""
    try:
        for line in STATUS.read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def resident_mb() -> float | None:
    """The process's resident memory now (VmRSS), MB."""
    return _status_mb("VmRSS")


def peak_mb() -> float | None:
    """The process's resident high-water mark (VmHWM) since the last `reset_peak`, MB."""
    return _status_mb("VmHWM")


def reset_peak() -> bool:
    """Return freed heap pages (malloc_trim) and reset the high-water mark to the resident size now;
    False where the system does not allow it (the peak then stays the process's whole-life one)."""
    name = ctypes.util.find_library("c")
    if name:
        try:
            ctypes.CDLL(name).malloc_trim(0)
        except (OSError, AttributeError):  # not glibc: nothing to trim
            pass
    try:
        CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return True
