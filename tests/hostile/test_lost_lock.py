"""Data lost: two writers of one folder (issue 13, item 4).

Without a lock two conversions into one OUT crashed each other and a failing run's clean-up
deleted the other's output. Now a second conversion (or training run) fails at once and leaves
the first alone; a lock left by a dead process is taken over.
"""

from __future__ import annotations

import subprocess
import sys

import geomola
from geomola.data.locks import folder_lock, lock_path
from tests.hostile.conftest import PausedConversion, one_line_error, rlbench_task, run_cli, tree


def test_second_conversion_into_the_same_out_fails_at_once(tmp_path, capsys):
    raw, out = rlbench_task(tmp_path / "raw"), tmp_path / "out"
    first = PausedConversion(raw, out, tmp_path / "child")
    try:
        during = tree(out)
        line = one_line_error(*run_cli(["convert", "rlbench", raw, out, "-q"], capsys))
        assert "another conversion is writing it" in line and str(first.proc.pid) in line
        assert tree(out) == during
    finally:
        assert first.release() == 0
    assert len(geomola.open_dataset(out)) == 2
    assert not lock_path(out).exists()


def test_second_overwrite_fails_and_out_survives(tmp_path, capsys):
    raw, out = rlbench_task(tmp_path / "raw"), tmp_path / "out"
    assert run_cli(["convert", "rlbench", raw, out, "-q"], capsys)[0] == 0
    first = PausedConversion(raw, out, tmp_path / "child", overwrite=True)
    try:
        line = one_line_error(*run_cli(["convert", "rlbench", raw, out, "-q", "--overwrite"], capsys))
        assert "another conversion is writing it" in line
    finally:
        assert first.release() == 0
    assert len(geomola.open_dataset(out)) == 2


def test_stale_lock_of_a_dead_process_is_taken_over(tmp_path, capsys):
    raw, out = rlbench_task(tmp_path / "raw"), tmp_path / "out"
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True
    )
    lock_path(out).write_text(dead.stdout)  # left behind by a conversion that was killed
    assert run_cli(["convert", "rlbench", raw, out, "-q"], capsys)[0] == 0
    assert len(geomola.open_dataset(out)) == 2 and not lock_path(out).exists()


def test_killed_conversion_with_workers_leaves_no_live_lock(tmp_path, capsys):
    raw, out = rlbench_task(tmp_path / "raw"), tmp_path / "out"
    script = (
        "import os, sys; from pathlib import Path; from geomola.data import store;"
        "from geomola.pipelines.driver import ConvertOptions, convert; from geomola.pipelines.rlbench import RLBenchSource;"
        "store.ShardWriter._append = lambda self, frame: os._exit(137);"
        "convert(RLBenchSource(), Path(sys.argv[1]), Path(sys.argv[2]), ConvertOptions(show_progress=False, jobs=2))"
    )
    assert (
        subprocess.run([sys.executable, "-c", script, str(raw), str(out)], check=False).returncode == 137
    )  # its workers outlive it
    assert run_cli(["convert", "rlbench", raw, out, "-q"], capsys)[0] == 0
    assert len(geomola.open_dataset(out)) == 2


def test_training_run_folder_is_locked(synthetic_dataset, tmp_path, capsys):
    run = tmp_path / "policy"
    run.mkdir()
    with folder_lock(run, "training run"):  # a training process holds the run
        line = one_line_error(
            *run_cli(
                ["train-policy", "--data", synthetic_dataset, "--out", run, "--no-latents", "--steps", "1"], capsys
            )
        )
    assert "another training run is writing it" in line
    assert list(run.iterdir()) == []


def test_pretrain_run_folder_is_locked(synthetic_dataset, tmp_path, capsys):
    run = tmp_path / "pt"
    with folder_lock(run, "training run"):
        line = one_line_error(
            *run_cli(
                ["pretrain", "--data", synthetic_dataset, "--out", run, "--steps", "1", "--vae-steps", "1"], capsys
            )
        )
    assert "another training run is writing it" in line
    assert not run.exists()
