"""Silent wrong results: raw files changed between a kill and the resume (issue 12, item 12).

A resumed conversion kept the shards it had finished before the kill even when their raw files
had changed since, mixing old and new recordings. Now every finished shard whose episodes' files
(names, sizes, mtimes) changed is converted again.
"""

from __future__ import annotations

import os

import cv2
import numpy as np

import geomola
from tests.hostile.conftest import PausedConversion, one_line_error, rlbench_task, run_cli


def _killed_in_third_shard(tmp_path):
    """RAW of 3 episodes and OUT of a conversion killed in episode 2 (shards 0 and 1 finished)."""
    raw, out = rlbench_task(tmp_path / "raw", n_episodes=3), tmp_path / "out"
    assert PausedConversion(raw, out, tmp_path / "child", pause_after=14).release("kill") == 137
    assert (out / "shards" / "shard-00001.zarr").exists() and not (out / "manifest.json").exists()
    return raw, out


def _resume(raw, out, capsys):
    return run_cli(["convert", "rlbench", raw, out, "-q", "--episodes-per-shard", "1"], capsys)


def test_resume_converts_again_a_shard_whose_raw_files_changed(tmp_path, capsys):
    raw, out = _killed_in_third_shard(tmp_path)
    png = raw / "all_variations" / "episodes" / "episode1" / "front_rgb" / "2.png"
    new = np.full((8, 8, 3), 77, np.uint8)
    cv2.imwrite(str(png), new)
    st = os.stat(png)
    os.utime(png, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    code, err = _resume(raw, out, capsys)
    assert code == 0, err
    np.testing.assert_array_equal(geomola.open_dataset(out).episode(1).rgb("front")[2], new)


def test_resume_notices_a_raw_file_removed_since_the_kill(tmp_path, capsys):
    raw, out = _killed_in_third_shard(tmp_path)
    gone = raw / "all_variations" / "episodes" / "episode1" / "front_depth" / "5.png"
    gone.unlink()
    line = one_line_error(*_resume(raw, out, capsys))
    assert "front_depth" in line and "has 5 PNGs" in line
