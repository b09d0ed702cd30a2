"""End to end through the `geomola` command: convert, info, validate, preview, and errors."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
from typer.testing import CliRunner

from geomola.cli.app import app
from tests.fixtures.rlbench_writer import write_rlbench_task

runner = CliRunner()


def test_convert_info_validate_preview(tmp_path):
    task = write_rlbench_task(tmp_path / "raw", n_episodes=2, n_frames=5, size=16)
    out = tmp_path / "ds"
    r = runner.invoke(app, ["convert", "rlbench", str(task), str(out), "--cameras", "front,wrist", "--jobs", "2"])
    assert r.exit_code == 0, r.output
    assert "2 episodes, 10 frames" in r.output
    r = runner.invoke(app, ["info", str(out), "--json"])
    info = json.loads(r.output)
    assert info["episodes"] == 2 and info["tasks"]["open_drawer"]["keyposes_per_episode"] > 0
    assert [c["name"] for c in info["cameras"]] == ["front", "wrist"]
    r = runner.invoke(app, ["info", str(out)])
    assert r.exit_code == 0 and "open_drawer" in r.output
    r = runner.invoke(app, ["validate", str(out)])
    assert r.exit_code == 0 and "ok" in r.output
    png = tmp_path / "p.png"
    r = runner.invoke(app, ["preview", str(out), "--episode", "1", "--out", str(png)])
    assert r.exit_code == 0, r.output
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 200 and img.shape[1] > 400


def test_errors_exit_nonzero_with_a_clear_line(tmp_path):
    (tmp_path / "empty").mkdir()
    proc = subprocess.run(
        [sys.executable, "-m", "geomola.cli.app", "convert", "rlbench", str(tmp_path / "empty"), str(tmp_path / "o")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 1
    assert "error:" in proc.stderr and "empty" in proc.stderr and "no RLBench task found" in proc.stderr
    assert not (tmp_path / "o").exists()
    proc = subprocess.run(
        [sys.executable, "-m", "geomola.cli.app", "validate", str(tmp_path / "empty")], capture_output=True, text=True
    )
    assert proc.returncode == 1 and "manifest.json is missing" in proc.stdout
