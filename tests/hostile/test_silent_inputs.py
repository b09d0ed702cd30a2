"""Silent wrong results: a wrong-size RGB frame blamed on its depth PNG, calibrations with strings
for numbers or a principal point far outside the image (issue 13, item 13)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from geomola.errors import InputError
from geomola.schemas.calibration import load_calibration
from tests.fixtures.aloha_writer import write_aloha_dataset
from tests.hostile.conftest import one_line_error, rlbench_task, run_cli


def _episode0(raw):
    return raw / "all_variations" / "episodes" / "episode0"


@pytest.mark.parametrize("frame", [3, 0])
def test_wrong_size_rgb_is_blamed_on_the_rgb_png(tmp_path, capsys, frame):
    raw = rlbench_task(tmp_path / "raw")
    bad = _episode0(raw) / "front_rgb" / f"{frame}.png"
    cv2.imwrite(str(bad), np.zeros((12, 10, 3), np.uint8))
    line = one_line_error(*run_cli(["convert", "rlbench", raw, tmp_path / "out", "-q"], capsys))
    assert f"front_rgb/{frame}.png: is 10x12" in line and "8x8" in line
    assert "front_depth" not in line.split(": is")[0]


def test_wrong_size_depth_is_still_blamed_on_the_depth_png(tmp_path, capsys):
    raw = rlbench_task(tmp_path / "raw")
    depth = _episode0(raw) / "front_depth" / "4.png"
    cv2.imwrite(str(depth), np.zeros((6, 6, 3), np.uint8))
    line = one_line_error(*run_cli(["convert", "rlbench", raw, tmp_path / "out", "-q"], capsys))
    assert "front_depth/4.png: is 6x6" in line


def _calibration(tmp_path, **camera) -> tuple:
    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=1, T=4, size=(8, 8))
    path = raw / "calibration.json"
    data = json.loads(path.read_text())
    data["cameras"]["top"].update(camera)
    path.write_text(json.dumps(data))
    return raw, path


@pytest.mark.parametrize("field, value", [("fx", "148"), ("cy", "4"), ("width", "8"), ("fy", True)])
def test_calibration_numbers_must_be_numbers(tmp_path, capsys, field, value):
    raw, path = _calibration(tmp_path, **{field: value})
    with pytest.raises(InputError, match=rf"cameras\.top\.{field}"):
        load_calibration(path)
    line = one_line_error(*run_cli(["convert", "aloha", raw, tmp_path / "out", "-q"], capsys))
    assert str(path) in line and f"cameras.top.{field}" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("cx, cy", [(5000.0, 4.0), (4.0, -300.0)])
def test_principal_point_far_outside_the_image_is_refused(tmp_path, cx, cy):
    _, path = _calibration(tmp_path, cx=cx, cy=cy)
    with pytest.raises(InputError, match="principal point"):
        load_calibration(path)


def test_principal_point_near_the_border_is_accepted(tmp_path):
    _, path = _calibration(tmp_path, cx=8.5, cy=-0.5)  # within 10% of an 8x8 image
    assert load_calibration(path).cameras["top"].cx == 8.5
