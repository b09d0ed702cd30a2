"""benchmarks/pretrain.py --whole-run: the growth verdict of the tiny run's time against its data."""

from __future__ import annotations

from benchmarks.pretrain import growth_lines


def test_time_growing_slower_than_the_frames_passes_and_faster_fails():
    rows = [
        {"frames": 1000, "total": 300.0},
        {"frames": 2000, "total": 450.0},  # 2x the frames, 1.5x the time
        {"frames": 2500, "total": 900.0},  # 2.5x the frames, 3x the time
    ]
    assert growth_lines(rows) == [
        "2000 vs 1000 frames (2.00x): time 1.50x, no faster than the data",
        "2500 vs 1000 frames (2.50x): time 3.00x, FASTER than the data",
    ]
