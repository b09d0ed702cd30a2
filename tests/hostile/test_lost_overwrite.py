"""Data lost: `--overwrite` and RAW/OUT overlaps (issue 13, item 3).

--overwrite used to delete OUT before the new conversion had read one episode: a failed or
killed new conversion destroyed the good dataset, and RAW inside OUT was deleted with it.
"""

from __future__ import annotations

import shutil

import geomola
from geomola.pipelines.outdir import recover_swap, retired_path, staging_path
from tests.hostile.conftest import PausedConversion, one_line_error, rlbench_task, run_cli, tree


def _convert_cli(raw, out, capsys, *extra):
    return run_cli(["convert", "rlbench", raw, out, "-q", *extra], capsys)


def _break(task):
    """Truncate the demo pickle of every episode of a task: nothing converts."""
    for pkl in task.rglob("low_dim_obs.pkl"):
        pkl.write_bytes(pkl.read_bytes()[:40])


def test_failed_overwrite_keeps_the_old_dataset(tmp_path, capsys):
    good = rlbench_task(tmp_path / "good")
    out = tmp_path / "out"
    assert _convert_cli(good, out, capsys)[0] == 0
    before = tree(out)
    bad = rlbench_task(tmp_path / "bad")
    _break(bad)
    line = one_line_error(*_convert_cli(bad, out, capsys, "--overwrite"))
    assert "low_dim_obs.pkl" in line
    assert tree(out) == before
    assert not staging_path(out).exists()


def test_killed_overwrite_keeps_the_old_dataset_and_resumes(tmp_path, capsys):
    old_raw, new_raw = rlbench_task(tmp_path / "old", n_episodes=1), rlbench_task(tmp_path / "new", n_episodes=3)
    out = tmp_path / "out"
    assert _convert_cli(old_raw, out, capsys)[0] == 0
    before = tree(out)
    child = PausedConversion(new_raw, out, tmp_path / "child", pause_after=8, overwrite=True)  # 8th frame: episode 2
    assert child.release("kill") == 137
    assert tree(out) == before  # the half-made new dataset sits beside OUT, not in it
    assert staging_path(out).exists()
    assert _convert_cli(new_raw, out, capsys, "--overwrite")[0] == 0  # resumes the staged conversion
    assert len(geomola.open_dataset(out)) == 3 and not staging_path(out).exists()


def test_overwrite_with_raw_inside_out_is_refused_and_raw_kept(tmp_path, capsys):
    out = tmp_path / "out"
    assert _convert_cli(rlbench_task(tmp_path / "first"), out, capsys)[0] == 0
    raw = shutil.move(str(tmp_path / "first"), str(out / "recordings")) + "/open_drawer"
    before = tree(out)
    line = one_line_error(*_convert_cli(raw, out, capsys, "--overwrite"))
    assert "holds RAW" in line
    assert tree(out) == before


def test_out_inside_raw_is_refused(tmp_path, capsys):
    raw = rlbench_task(tmp_path / "raw")
    line = one_line_error(*_convert_cli(raw, raw / "converted", capsys))
    assert "inside RAW" in line
    assert not (raw / "converted").exists()


def test_out_equal_to_raw_is_refused(tmp_path, capsys):
    raw = rlbench_task(tmp_path / "raw")
    before = tree(raw)
    line = one_line_error(*_convert_cli(raw, raw, capsys, "--overwrite"))
    assert "is RAW itself" in line
    assert tree(raw) == before


def _folder(path, manifest: str | None):
    path.mkdir(parents=True)
    (path / "data").write_text(str(path.name))
    if manifest is not None:
        (path / "manifest.json").write_text(manifest)
    return path


def test_swap_cut_between_its_renames_is_finished_by_the_next_run(tmp_path):
    out = tmp_path / "out"
    _folder(retired_path(out), "old")
    _folder(staging_path(out), "new")  # complete: it has its manifest
    recover_swap(out, "manifest.json")
    assert (out / "manifest.json").read_text() == "new"
    assert not retired_path(out).exists() and not staging_path(out).exists()


def test_swap_cut_before_the_new_dataset_was_complete_restores_the_old(tmp_path):
    out = tmp_path / "out"
    _folder(retired_path(out), "old")
    _folder(staging_path(out), None)
    recover_swap(out, "manifest.json")
    assert (out / "manifest.json").read_text() == "old"
