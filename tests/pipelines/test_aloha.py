"""The ALOHA converter: both image layouts, both depth variants, calibration, poses, keyposes, bad input."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys

import cv2
import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

import geomola
from geomola.errors import InputError
from geomola.pipelines.aloha import AlohaSource
from geomola.pipelines.driver import ConvertOptions, convert
from geomola.schemas.calibration import (
    CALIBRATION_EXAMPLE,
    AlohaCalibration,
    calibration_json_schema,
    load_calibration,
)
from tests.fixtures.aloha_writer import (
    BOX,
    CAM_HEIGHT,
    calibration_for,
    camera_calibration,
    write_aloha_dataset,
    write_aloha_episode,
)

QUIET = ConvertOptions(show_progress=False)
HAS_MUJOCO = importlib.util.find_spec("mujoco") is not None and importlib.util.find_spec("gym_aloha") is not None
needs_mujoco = pytest.mark.skipif(not HAS_MUJOCO, reason="mujoco / gym-aloha not installed")


def _convert(raw, out, **kwargs):
    convert(AlohaSource(**kwargs), raw, out, QUIET)
    return geomola.open_dataset(out)


# ---------------------------------------------------------------------------- images


def test_compressed_layout_decodes_to_exactly_what_was_encoded(tmp_path):
    ep = write_aloha_episode(
        tmp_path / "raw" / "episode_0.hdf5", T=4, cameras=("top", "cam_low"), compressed=True, ee_pose=True
    )
    calibration_for(("top", "cam_low"), (24, 32)).save(tmp_path / "raw" / "calibration.json")
    ds = _convert(tmp_path / "raw", tmp_path / "ds")
    with h5py.File(ep.path) as f:
        assert f.attrs["compress"] and f["/compress_len"].shape == (2, 4) and f["/compress_len"].dtype == np.float32
        assert f["/observations/images/top"].ndim == 2  # (T, L) zero-padded buffers
    stored = ds.episode(0).rgb("top")
    for t in range(4):
        expected = cv2.imdecode(ep.jpeg["top"][t], cv2.IMREAD_COLOR)
        np.testing.assert_array_equal(stored[t], expected)  # the decoder's output, no channel swap
        original = ep.rgb["top"][t].astype(int)
        assert np.abs(stored[t].astype(int) - original).mean() < 15  # JPEG loss only (quality 50, as ACT writes)
        assert np.abs(stored[t][..., ::-1].astype(int) - original).mean() > 50  # a swap would show


def test_plain_layout_keeps_rgb_bit_exact(tmp_path):
    ep = write_aloha_episode(tmp_path / "raw" / "episode_0.hdf5", T=3, ee_pose=True)
    calibration_for(("top",), (24, 32)).save(tmp_path / "raw" / "calibration.json")
    ds = _convert(tmp_path / "raw", tmp_path / "ds")
    np.testing.assert_array_equal(ds.episode(0).rgb("top"), ep.rgb["top"])


# ---------------------------------------------------------------------------- depth and cameras


@pytest.mark.parametrize(
    "layout,dtype",
    [("cam_depth", "float32"), ("images_depth", "uint16"), ("cam_depth", "uint16"), ("images_depth", "float32")],
)
def test_depth_variants_land_on_the_table_and_box(tmp_path, layout, dtype):
    write_aloha_dataset(tmp_path / "raw", n_episodes=1, T=3, depth=layout, depth_dtype=dtype, ee_pose=True)
    ds = _convert(tmp_path / "raw", tmp_path / "ds")
    pm = ds.episode(0).pointmap("top")[0].astype(np.float64)
    z = pm[..., 2]
    on_box = np.abs(z - BOX[2]) < 2e-3
    assert on_box.any() and (np.abs(z[~on_box]) < 2e-3).all()
    np.testing.assert_allclose(pm[on_box][:, :2].mean(0), BOX[:2], atol=0.01)
    # Pixel (0, 0) by hand: camera at (0, 0.6, 0.8) looking down, x right = world +x, y down = world -y.
    cal = camera_calibration(0, (24, 32))
    x = (0 - cal.cx) / cal.fx * CAM_HEIGHT
    y = (0 - cal.cy) / cal.fy * CAM_HEIGHT
    np.testing.assert_allclose(pm[0, 0], [x, 0.6 - y, 0.0], atol=2e-3)


def test_depth_scale_option_overrides_millimetres(tmp_path):
    write_aloha_dataset(tmp_path / "raw", n_episodes=1, T=2, depth="images_depth", depth_dtype="uint16", ee_pose=True)
    ds = _convert(tmp_path / "raw", tmp_path / "ds", depth_scale=0.002)
    z = ds.episode(0).pointmap("top")[0][..., 2].astype(np.float64)
    assert np.median(z) == pytest.approx(CAM_HEIGHT - 2 * CAM_HEIGHT, abs=3e-3)  # depth read as twice as far
    assert ds.manifest.conversion["options"]["depth_scale"] == 0.002


def test_camera_without_depth_needs_rgb_only(tmp_path):
    write_aloha_dataset(tmp_path / "raw", n_episodes=1, T=3, depth=None, ee_pose=True)
    with pytest.raises(
        InputError, match="/observations/images/top_depth and /observations/images_depth/top.*--rgb-only"
    ):
        _convert(tmp_path / "raw", tmp_path / "ds")
    assert not (tmp_path / "ds").exists()
    ds = _convert(tmp_path / "raw", tmp_path / "ds", rgb_only=True)
    assert [(c.name, c.has_depth) for c in ds.manifest.cameras] == [("top", False)]
    assert not ds.shard(0).has("cameras/top/pointmap") and ds.episode(0).rgb("top").shape == (3, 24, 32, 3)


def test_cameras_option_and_image_size(tmp_path):
    write_aloha_dataset(tmp_path / "raw", n_episodes=1, T=2, cameras=("top", "cam_low"), ee_pose=True)
    ds = _convert(tmp_path / "raw", tmp_path / "ds", cameras=["cam_low"], image_size=(12, 16))
    assert [(c.name, c.height, c.width) for c in ds.manifest.cameras] == [("cam_low", 12, 16)]
    with pytest.raises(InputError, match="has no camera \\['wrist'\\]"):
        _convert(tmp_path / "raw", tmp_path / "ds2", cameras=["wrist"])


# ---------------------------------------------------------------------------- low-dim, poses, keyposes


def test_joints_grippers_extras_instructions_and_fps(tmp_path):
    raw = write_aloha_dataset(tmp_path / "transfer_cube", n_episodes=2, T=20, ee_pose=True)
    ds = _convert(raw, tmp_path / "ds")  # RAW/instructions.json is found by itself
    m = ds.manifest
    assert (m.source, m.n_arms, m.joint_dim, m.fps) == ("aloha", 2, 14, 50.0)
    assert m.extras == {"action": [14], "qvel": [14]}
    assert m.keypose_method.name == "gripper_stop_union"
    assert m.conversion["options"]["calibration_data"]["cameras"]["top"]["width"] == 32
    ep = ds.episode(1)
    with h5py.File(raw / "episode_1.hdf5") as f:
        qpos, qvel, action, ee = (
            f[k][:] for k in ("/observations/qpos", "/observations/qvel", "/action", "/observations/ee_pose")
        )
    np.testing.assert_array_equal(ep.get("joints"), qpos)
    np.testing.assert_array_equal(ep.get("extras/action"), action)
    np.testing.assert_array_equal(ep.get("extras/qvel"), qvel)
    np.testing.assert_array_equal(ep.get("gripper_raw"), qpos[:, [6, 13]])
    # the state is the commanded gripper, open above half; the measured opening stays raw
    np.testing.assert_array_equal(ep.get("gripper"), (action[:, [6, 13]] > 0.5).astype(np.float32))
    np.testing.assert_allclose(ep.get("ee_pose"), ee, atol=1e-6)
    assert ep.record.task == "transfer_cube" and ep.record.instructions == ["transfer the cube"]
    assert ep.record.extra["ee_pose_from"] == "file" and ep.record.extra["sim"] is True
    # Right gripper closes at T//3 = 6, left at T//2 = 10, arms hold still from frame 10 on.
    # the fixture's action is the next frame's qpos, so commanded gripper changes come one frame early
    assert ep.record.keyposes == [5, 9, 19]
    ds2 = _convert(raw, tmp_path / "ds2", instruction="pick it", fps=25)
    assert ds2.manifest.fps == 25.0 and ds2.episode(0).record.instructions == ["pick it"]


def test_fps_attribute_is_read(tmp_path):
    write_aloha_episode(tmp_path / "raw" / "episode_0.hdf5", T=3, fps_attr=25.0, ee_pose=True)
    calibration_for(("top",), (24, 32)).save(tmp_path / "raw" / "calibration.json")
    assert _convert(tmp_path / "raw", tmp_path / "ds").manifest.fps == 25.0


@needs_mujoco
def test_forward_kinematics_known_poses():
    from geomola.pipelines.aloha_fk import forward_kinematics

    q = np.zeros((1, 14))
    poses = forward_kinematics(q)
    # At zero joints the tool frames sit where the XML puts the mocap bodies, unrotated.
    np.testing.assert_allclose(poses[0, :, :3], [[0.095, 0.5, 0.425], [-0.095, 0.5, 0.425]], atol=1e-9)
    np.testing.assert_allclose(np.abs(poses[0, :, 6]), 1.0, atol=1e-9)
    # The waist turns the left arm about its base at (-0.469, 0.5): radius 0.564 is kept.
    q[0, 0] = np.pi / 2
    p = forward_kinematics(q)[0, 0, :3]
    np.testing.assert_allclose(p, [-0.469, 0.5 + 0.564, 0.425], atol=1e-6)


@needs_mujoco
@pytest.mark.sim
def test_forward_kinematics_matches_the_simulators_ee_pose():
    pytest.importorskip("dm_control")
    import mujoco

    from geomola.pipelines.aloha_fk import forward_kinematics
    from geomola.sim.aloha_env import AlohaSimEnv

    env = AlohaSimEnv(render=False)
    rng = np.random.default_rng(0)
    for _ in range(3):
        target = env.ee_state()
        target[:, :3] += rng.uniform(-0.05, 0.05, size=(2, 3))  # move both arms somewhere else
        for _ in range(10):
            env.step(target)
        mujoco.mj_kinematics(env.model, env.data)  # body poses of the current qpos (a step leaves them one substep old)
        np.testing.assert_allclose(forward_kinematics(env.qpos()[None])[0], env.ee_pose(), atol=1e-6)
    env.close()


@needs_mujoco
def test_fk_when_the_file_has_no_ee_pose_in_the_calibration_world(tmp_path):
    from geomola.pipelines.aloha_fk import forward_kinematics

    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=1, T=4, ee_pose=False)
    ds = _convert(raw, tmp_path / "ds")
    with h5py.File(raw / "episode_0.hdf5") as f:
        qpos = f["/observations/qpos"][:]
    fk = forward_kinematics(qpos)
    np.testing.assert_allclose(ds.episode(0).get("ee_pose"), fk, atol=1e-6)
    assert ds.episode(0).record.extra["ee_pose_from"] == "fk"
    cal = calibration_for(("top",), (24, 32))
    shift = np.eye(4)
    shift[:3, 3] = (1.0, 0.0, 0.0)
    cal.model_to_world = shift.tolist()
    ds2 = _convert(raw, tmp_path / "ds2", calibration=cal)
    np.testing.assert_allclose(ds2.episode(0).get("ee_pose")[..., 0], fk[..., 0] + 1.0, atol=1e-6)


def test_fk_without_gym_aloha_says_what_to_install(tmp_path, monkeypatch):
    from geomola.errors import GeomolaError
    from geomola.pipelines import aloha_fk

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "gym_aloha" else real(name, *a))
    monkeypatch.setattr(aloha_fk, "_MODEL_CACHE", {})
    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=1, T=3, ee_pose=False)
    with pytest.raises(GeomolaError, match="needs mujoco and gym-aloha.*/observations/ee_pose"):
        _convert(raw, tmp_path / "ds")
    assert not (tmp_path / "ds").exists()


# ---------------------------------------------------------------------------- calibration


def test_missing_calibration_says_how_to_write_one(tmp_path):
    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=1, T=2, calibration=False)
    with pytest.raises(InputError, match="no camera calibration given") as err:
        _convert(raw, tmp_path / "ds")
    text = str(err.value)
    assert "--calibration" in text and '"c2w"' in text and "fx" in text
    assert not (tmp_path / "ds").exists()


def test_calibration_errors_name_the_file(tmp_path):
    bad = tmp_path / "cams.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not readable JSON") as err:
        load_calibration(bad)
    assert str(bad) in str(err.value)
    example = json.loads(json.dumps(CALIBRATION_EXAMPLE))
    example["cameras"]["cam_high"]["c2w"][0][0] = 2.0
    bad.write_text(json.dumps(example))
    with pytest.raises(InputError, match="cameras.cam_high.c2w.*not a proper rotation"):
        load_calibration(bad)
    with pytest.raises(InputError, match="calibration file not found"):
        load_calibration(tmp_path / "nope.json")


def test_calibration_schema_file_matches_the_model():
    from pathlib import Path

    import jsonschema

    import geomola.schemas.calibration as module

    on_disk = json.loads(Path(module.__file__).with_name("calibration.schema.json").read_text())
    assert on_disk == calibration_json_schema()
    jsonschema.validate(CALIBRATION_EXAMPLE, on_disk)
    AlohaCalibration.model_validate(CALIBRATION_EXAMPLE)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"cameras": {"c": {"fx": -1}}}, on_disk)


def test_calibration_size_must_match_the_images(tmp_path):
    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=1, T=2, ee_pose=True, calibration=False)
    calibration_for(("top",), (48, 64)).save(raw / "calibration.json")
    with pytest.raises(InputError, match="calibrated at 64x48 but .* records 32x24"):
        _convert(raw, tmp_path / "ds")


# ---------------------------------------------------------------------------- bad files


def test_truncated_hdf5_and_skip(tmp_path):
    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=2, T=6, ee_pose=True)
    bad = raw / "episode_1.hdf5"
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="cannot be opened as HDF5") as err:
        _convert(raw, tmp_path / "ds")
    assert str(bad) in str(err.value) and not (tmp_path / "ds").exists()
    manifest = convert(AlohaSource(), raw, tmp_path / "ds", ConvertOptions(show_progress=False, on_error="skip"))
    assert manifest.num_episodes == 1
    assert manifest.skipped[0].path == str(bad) and "truncated" in manifest.skipped[0].reason


def test_mismatched_lengths_and_skip(tmp_path):
    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=2, T=6, ee_pose=True)
    write_aloha_episode(raw / "episode_1.hdf5", T=6, image_frames=5, ee_pose=True)
    with pytest.raises(
        InputError, match="mismatched lengths: /observations/images/top has 5 frames but /observations/qpos has 6"
    ):
        _convert(raw, tmp_path / "ds")
    assert not (tmp_path / "ds").exists()
    manifest = convert(
        AlohaSource(), raw, tmp_path / "ds", ConvertOptions(show_progress=False, on_error="skip", jobs=2)
    )
    assert manifest.num_episodes == 1 and manifest.skipped[0].path.endswith("episode_1.hdf5")
    assert "mismatched lengths" in manifest.skipped[0].reason


def test_an_episode_failing_to_open_in_a_worker_fails_the_conversion_naming_it(tmp_path):
    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=3, T=6, ee_pose=True)
    write_aloha_episode(raw / "episode_2.hdf5", T=6, image_frames=5, ee_pose=True)
    with pytest.raises(InputError, match="mismatched lengths") as err:
        convert(AlohaSource(), raw, tmp_path / "ds", ConvertOptions(show_progress=False, jobs=2))
    assert str(raw / "episode_2.hdf5") in str(err.value) and not (tmp_path / "ds").exists()


def test_missing_qpos_names_the_dataset(tmp_path):
    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=1, T=3, ee_pose=True)
    with h5py.File(raw / "episode_0.hdf5", "a") as f:
        del f["/observations/qpos"]
    with pytest.raises(InputError, match="lacks the dataset /observations/qpos"):
        _convert(raw, tmp_path / "ds")


# ---------------------------------------------------------------------------- CLI


def test_cli_convert_aloha_end_to_end(tmp_path):
    from geomola.cli.app import app

    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=3, T=5, compressed=True, ee_pose=True, calibration=False)
    calibration_for(("top",), (24, 32)).save(tmp_path / "cams.json")
    runner = CliRunner()
    r = runner.invoke(
        app,
        [
            "convert",
            "aloha",
            str(raw),
            str(tmp_path / "ds"),
            "--calibration",
            str(tmp_path / "cams.json"),
            "--instruction",
            "transfer the cube",
            "--jobs",
            "2",
            "--episodes-per-shard",
            "2",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "3 episodes, 15 frames" in r.output
    ds = geomola.open_dataset(tmp_path / "ds")
    assert len(ds.manifest.shards) == 2 and ds.episode(2).record.instructions == ["transfer the cube"]


def test_cli_missing_calibration_exits_nonzero(tmp_path):
    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=1, T=2, calibration=False)
    proc = subprocess.run(
        [sys.executable, "-m", "geomola.cli.app", "convert", "aloha", str(raw), str(tmp_path / "o")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 1 and "no camera calibration given" in proc.stderr and "--calibration" in proc.stderr
    assert not (tmp_path / "o").exists()
