"""End to end through `geomola export lerobot|3dda` and `geomola convert lerobot|3dda`."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

import geomola
from geomola.cli.app import app
from tests.fixtures.synthetic import write_synthetic_dataset

runner = CliRunner()


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    return write_synthetic_dataset(
        tmp_path_factory.mktemp("eco") / "ds", n_episodes=2, length=8, cameras=("front",), n_arms=1
    )


def test_lerobot_export_and_convert_back(ds, tmp_path):
    pytest.importorskip("pyarrow", reason="pyarrow is not installed (pip install 'geomola[ecosystem]')")
    r = runner.invoke(app, ["export", "lerobot", str(ds), str(tmp_path / "lr")])
    assert r.exit_code == 0, r.output
    assert "LeRobotDataset v3.0, 2 episodes, 16 frames" in r.output
    r = runner.invoke(app, ["convert", "lerobot", str(tmp_path / "lr"), str(tmp_path / "back")])
    assert r.exit_code == 0, r.output
    assert "2 episodes, 16 frames" in r.output and "lacks" not in r.output
    a, b = geomola.open_dataset(ds), geomola.open_dataset(tmp_path / "back")
    np.testing.assert_array_equal(a.episode(1).pointmap("front"), b.episode(1).pointmap("front"))


def test_3dda_export_and_convert_back(ds, tmp_path):
    r = runner.invoke(app, ["export", "3dda", str(ds), str(tmp_path / "dd")])
    assert r.exit_code == 0, r.output
    assert "2 episodes in 2 task+variation folders" in r.output
    r = runner.invoke(app, ["convert", "3dda", str(tmp_path / "dd"), str(tmp_path / "back")])
    assert r.exit_code == 0, r.output
    assert "keyframe observations" in r.output
    assert geomola.open_dataset(tmp_path / "back").manifest.extras == {"action": [8]}


def test_mistakes_and_bad_input(ds, tmp_path):
    r = runner.invoke(app, ["export", "lerobot", str(ds), str(tmp_path / "x"), "--video", "mpeg2"])
    assert r.exit_code == 2
    proc = subprocess.run(
        [sys.executable, "-m", "geomola.cli.app", "convert", "lerobot", str(ds), str(tmp_path / "o")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 1 and "not a LeRobot dataset: meta/info.json is missing" in proc.stderr
    assert not (tmp_path / "o").exists()
    (tmp_path / "empty").mkdir()
    proc = subprocess.run(
        [sys.executable, "-m", "geomola.cli.app", "convert", "3dda", str(tmp_path / "empty"), str(tmp_path / "o")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 1 and "holds no 3dda episodes" in proc.stderr
