"""Peak resident memory of a phase: the high-water mark, reset before the phase, sees what it allocated."""

from __future__ import annotations

import pytest
import torch

from benchmarks._memory import peak_mb, reset_peak, resident_mb


def _touch(mb: int) -> None:
    """Allocate and write `mb` MB (written pages are resident), then free them."""
    x = torch.ones(mb * 2**18)  # float32: 4 bytes each
    del x


def test_the_peak_after_a_reset_is_the_phase_s_own():
    if not reset_peak():
        pytest.skip("this system does not allow resetting the resident high-water mark")
    _touch(200)
    assert reset_peak()
    base = resident_mb()
    _touch(40)
    added = peak_mb() - base
    assert 35 < added < 120  # the 40 MB phase, not the 200 MB one before the reset
