"""The calibration file: its model, and that it back-projects the rendered depth onto the physics."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from geomola.errors import InputError
from geomola.sim.calibration import AlohaCalibration, CameraCalibration, schema_json

IDENTITY = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]


def _cam(**kw) -> dict:
    base = dict(fx=100.0, fy=100.0, cx=31.5, cy=23.5, width=64, height=48, c2w=IDENTITY)
    base.update(kw)
    return base


def test_model_round_trip_and_schema(tmp_path):
    cal = AlohaCalibration(world_frame="mujoco_world", cameras={"top": CameraCalibration(**_cam())})
    cal.save(tmp_path / "cal.json")
    back = AlohaCalibration.load(tmp_path / "cal.json")
    assert back == cal
    np.testing.assert_array_equal(back.camera("top").intrinsics(), [[100, 0, 31.5], [0, 100, 23.5], [0, 0, 1]])
    schema = json.loads(schema_json())
    assert schema["required"] == ["cameras"]
    assert {"fx", "fy", "cx", "cy", "width", "height", "c2w"} <= set(schema["$defs"]["CameraCalibration"]["required"])
    with pytest.raises(InputError, match="no calibration for camera 'cam_high'"):
        back.camera("cam_high")


@pytest.mark.parametrize(
    "bad, message",
    [
        (_cam(c2w=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "4x4"),
        (_cam(c2w=[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), "proper rotation"),
        (_cam(c2w=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]), "last row"),
        (_cam(fx=-100.0), "cameras.top.fx"),
        (_cam(focal=3.0), "focal"),
    ],
)
def test_bad_files_name_the_file_and_the_problem(tmp_path, bad, message):
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"world_frame": "w", "cameras": {"top": bad}}))
    with pytest.raises(InputError, match=message) as err:
        AlohaCalibration.load(path)
    assert str(path) in str(err.value)


def test_missing_and_truncated_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        AlohaCalibration.load(tmp_path / "nope.json")
    (tmp_path / "cut.json").write_text('{"world_frame": "w", "cam')
    with pytest.raises(InputError, match="not readable JSON"):
        AlohaCalibration.load(tmp_path / "cut.json")


# ---------------------------------------------------------------- against the physics
@pytest.fixture(scope="module")
def settled(gl_ok):
    """Top and angle renders of transfer-cube seed 3 once the dropped cube rests, with their calibrations."""
    pytest.importorskip("gym_aloha", reason="gym-aloha is not installed (pip install 'geomola[sim]')")
    from geomola.sim.aloha_env import AlohaSimEnv
    from geomola.sim.recorder import camera_calibration

    out = {}
    for camera in ("top", "angle"):
        with AlohaSimEnv("transfer-cube", camera=camera, height=240, width=320) as env:
            env.reset(3)
            hold = env.mocap_target()
            for _ in range(25):  # the cube falls from z = 0.05 and settles
                env.step(hold)
            rgb, depth = env.render()
            cal = AlohaCalibration.model_validate_json(camera_calibration(env).model_dump_json())
            out[camera] = dict(
                depth=depth,
                cal=cal.camera(camera),
                cube=env.object_pose("red_box_joint"),
                half=env.geom_half_size("red_box"),
            )
    return out


def _points(entry) -> np.ndarray:
    from geomola.geometry.backproject import backproject_np

    cam = entry["cal"]
    return backproject_np(entry["depth"], cam.intrinsics(), cam.camera_to_world())


def _pixel_of(entry, xyz) -> tuple[int, int]:
    cam = entry["cal"]
    c2w = cam.camera_to_world()
    p = c2w[:3, :3].T @ (np.asarray(xyz) - c2w[:3, 3])
    assert p[2] > 0, "point behind the camera"
    u, v = (cam.intrinsics() @ (p / p[2]))[:2]
    return int(round(v)), int(round(u))


@pytest.mark.sim
def test_top_camera_is_opencv_looking_down(settled):
    cam = settled["top"]["cal"]
    c2w = cam.camera_to_world()
    np.testing.assert_allclose(c2w[:3, 3], [0, 0.6, 0.8], atol=1e-9)
    np.testing.assert_allclose(c2w[:3, 2], [0, 0, -1], atol=1e-9)  # optical axis straight down
    # fovy 78 degrees over 240 rows: fy = 120 / tan(39 deg)
    assert cam.fy == pytest.approx(120 / math.tan(math.radians(39)), rel=1e-9) and cam.fx == cam.fy
    assert (cam.cx, cam.cy, cam.width, cam.height) == (159.5, 119.5, 320, 240)


@pytest.mark.sim
@pytest.mark.parametrize("camera", ["top", "angle"])
def test_table_plane_back_projects_to_z0(settled, camera):
    entry = settled[camera]
    pts = _points(entry)
    # table points away from the arms (y = 0.5) and the cube (y <= 0.6): a patch in front
    for xyz in [(-0.2, 0.75, 0.0), (0.0, 0.8, 0.0), (0.25, 0.7, 0.0), (0.1, 0.85, 0.0)]:
        r, c = _pixel_of(entry, xyz)
        patch = pts[r - 1 : r + 2, c - 1 : c + 2].reshape(-1, 3)
        assert np.abs(patch[:, 2]).max() < 5e-3, (xyz, patch)
        # and the pixel it projects to sees that very spot (within about a pixel's footprint)
        assert np.linalg.norm(pts[r, c, :2] - xyz[:2]) < 0.01


@pytest.mark.sim
def test_cube_top_face_within_1cm_of_physics(settled):
    entry = settled["top"]
    cube, half = entry["cube"], entry["half"]
    assert cube[2] == pytest.approx(half[2], abs=1e-3)  # resting on the table
    pts = _points(entry)
    top = cube[:3] + [0, 0, half[2]]
    r, c = _pixel_of(entry, top)
    patch = pts[r - 1 : r + 2, c - 1 : c + 2].reshape(-1, 3)
    assert np.linalg.norm(patch - top, axis=1).max() < 0.01
    # every point of the face region is at the face height
    inside = (np.abs(pts[..., 0] - cube[0]) < half[0] - 3e-3) & (np.abs(pts[..., 1] - cube[1]) < half[1] - 3e-3)
    assert inside.sum() > 20
    np.testing.assert_allclose(pts[inside][:, 2], top[2], atol=0.01)
