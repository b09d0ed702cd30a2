"""Tracebacks: failures that are not the converters' own (issue 13, item 8).

A corrupt deflate stream in a CALVIN npz raised zlib.error, a read-only or missing parent, OUT
being a file and an absurd --image-size raised OS or cv2 errors: tracebacks that bypassed
--on-error skip and could leave a half-made OUT. Each must be one clear line naming the file.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from pathlib import Path

import pytest

from geomola.pipelines.outdir import staging_path
from tests.fixtures.calvin_writer import frame_file, write_calvin_split
from tests.fixtures.synthetic import SyntheticSource
from tests.hostile.conftest import one_line_error, rlbench_task, run_cli

SMALL = {"static_size": 16, "gripper_size": 8, "tactile_size": (4, 4)}


def corrupt_member(npz: Path, member: str) -> None:
    """Overwrite the start of one member's deflate stream with 0xFF (an invalid block type)."""
    with zipfile.ZipFile(npz) as z:
        info = z.getinfo(member)
    data = bytearray(npz.read_bytes())
    name_len, extra_len = (
        int.from_bytes(data[info.header_offset + o : info.header_offset + o + 2], "little") for o in (26, 28)
    )
    start = info.header_offset + 30 + name_len + extra_len
    data[start : start + 16] = b"\xff" * 16
    npz.write_bytes(bytes(data))


@pytest.fixture()
def calvin(tmp_path):
    """A CALVIN split of two play episodes of 6 frames."""
    return write_calvin_split(tmp_path / "training", n_episodes=2, episode_len=6, lang=False, **SMALL)


def _calvin(split, out, capsys, *extra):
    return run_cli(["convert", "calvin", split, out, "--segments", "play", "-q", *extra], capsys)


def test_corrupt_deflate_stream_in_an_image_is_one_line(calvin, tmp_path, capsys):
    bad = frame_file(calvin.path, calvin.episodes[1][0] + 2)
    corrupt_member(bad, "rgb_static.npy")
    line = one_line_error(*_calvin(calvin.path, tmp_path / "out", capsys))
    assert bad.name in line and "error" in line.lower()
    assert not (tmp_path / "out").exists()


def test_corrupt_deflate_stream_is_skipped_with_on_error_skip(calvin, tmp_path, capsys):
    bad = frame_file(calvin.path, calvin.episodes[1][0] + 2)
    corrupt_member(bad, "rgb_static.npy")
    code, err = _calvin(calvin.path, tmp_path / "out", capsys, "--on-error", "skip")
    assert code == 0, err
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["num_episodes"] == 1
    assert len(manifest["skipped"]) == 1 and bad.name in manifest["skipped"][0]["reason"]


def test_corrupt_deflate_stream_in_low_dim_data_is_skipped(calvin, tmp_path, capsys):
    bad = frame_file(calvin.path, calvin.episodes[0][0] + 1)
    corrupt_member(bad, "robot_obs.npy")
    line = one_line_error(*_calvin(calvin.path, tmp_path / "fail", capsys))
    assert bad.name in line
    code, err = _calvin(calvin.path, tmp_path / "out", capsys, "--on-error", "skip")
    assert code == 0, err
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["num_episodes"] == 1 and bad.name in manifest["skipped"][0]["reason"]


def test_out_is_a_file(tmp_path, capsys):
    raw, out = rlbench_task(tmp_path / "raw"), tmp_path / "out.txt"
    out.write_text("keep me")
    line = one_line_error(*run_cli(["convert", "rlbench", raw, out, "-q"], capsys))
    assert "is a file" in line and str(out) in line
    assert out.read_text() == "keep me"


def test_out_is_a_file_with_overwrite(tmp_path, capsys):
    raw, out = rlbench_task(tmp_path / "raw"), tmp_path / "out.txt"
    out.write_text("keep me")
    line = one_line_error(*run_cli(["convert", "rlbench", raw, out, "-q", "--overwrite"], capsys))
    assert "is a file" in line
    assert out.read_text() == "keep me" and not staging_path(out).exists()


def test_out_under_a_file(tmp_path, capsys):
    raw, parent = rlbench_task(tmp_path / "raw"), tmp_path / "plain"
    parent.write_text("")
    line = one_line_error(*run_cli(["convert", "rlbench", raw, parent / "out", "-q"], capsys))
    assert "is a file" in line and str(parent) in line


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_parent(tmp_path, capsys):
    raw, parent = rlbench_task(tmp_path / "raw"), tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        line = one_line_error(*run_cli(["convert", "rlbench", raw, parent / "out", "-q"], capsys))
    finally:
        parent.chmod(0o755)
    assert "not writable" in line and str(parent) in line
    assert list(parent.iterdir()) == []


def test_parent_on_a_file_system_that_refuses_writes(tmp_path, capsys):
    raw = rlbench_task(tmp_path / "raw")  # /proc refuses new folders even to root
    line = one_line_error(*run_cli(["convert", "rlbench", raw, "/proc/geomola-hostile/out", "-q"], capsys))
    assert "/proc/geomola-hostile" in line


@pytest.mark.parametrize("size", ["100000", "2x99999"])
def test_absurd_image_size_is_refused_before_any_work(tmp_path, capsys, size):
    raw, out = rlbench_task(tmp_path / "raw"), tmp_path / "out"
    code, err = run_cli(["convert", "rlbench", raw, out, "-q", "--image-size", size], capsys)
    assert code == 2 and "Traceback" not in err  # a usage mistake: the usage line and one error line
    assert err.startswith("Usage: ") and "Invalid value for '--image-size'" in err and "more than 4096" in err
    assert not out.exists()


class FailingSource(SyntheticSource):
    """A synthetic source whose episode 1 fails to open (OSError) and episode 2 to decode (zlib.error)."""

    def open_episode(self, item):
        if item.info["i"] == 1:
            raise OSError(5, "Input/output error", item.path)
        opened = super().open_episode(item)
        opened.context["i"] = item.info["i"]
        return opened

    def decode_frames(self, context, frames):
        if context["i"] == 2 and 3 in frames:
            raise zlib.error("Error -3 while decompressing data: invalid stored block lengths")
        return super().decode_frames(context, frames)


def _failing_convert(tmp_path, on_error: str):
    from geomola.pipelines.driver import ConvertOptions, convert

    raw = tmp_path / "raw"
    raw.mkdir(exist_ok=True)
    source = FailingSource(n_episodes=4, length=6, cameras=("front",), size=(8, 8), n_arms=1, seed=0)
    return convert(
        source, raw, tmp_path / "out", ConvertOptions(show_progress=False, on_error=on_error, episodes_per_shard=2)
    )


def test_foreign_errors_of_a_reader_fail_naming_the_episode(tmp_path):
    from geomola.errors import InputError

    with pytest.raises(InputError, match=r"ep1: cannot be read \(OSError: Input/output error\)"):
        _failing_convert(tmp_path, "fail")
    assert not (tmp_path / "out").exists()


def test_foreign_errors_of_a_reader_are_skipped_per_episode(tmp_path):
    manifest = _failing_convert(tmp_path, "skip")
    assert manifest.num_episodes == 2
    reasons = {Path(s.path).name: s.reason for s in manifest.skipped}
    assert set(reasons) == {"ep1", "ep2"}
    assert "OSError" in reasons["ep1"] and "zlib.error" in reasons["ep2"]
