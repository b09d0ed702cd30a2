"""3D views: scene points and frusta (known answers), PLY/GLB read back with trimesh, the rerun
recording read back with rerun's chunk API, and the `view` / `export ply|glb` commands end to end."""

from __future__ import annotations

import numpy as np
import pytest

from geomola.data.dataset import open_dataset
from geomola.eval import scene_points as sp
from tests.fixtures.synthetic import write_synthetic_dataset


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    """Two cameras, two arms, 3 episodes of 12 frames (keyposes [4, 9, 11] in episode 0)."""
    root = tmp_path_factory.mktemp("views") / "ds"
    return open_dataset(write_synthetic_dataset(root, n_episodes=3, length=12, cameras=("front", "side"), n_arms=2))


def _cli(args: list[str]):
    from geomola.cli.app import main

    def run():
        try:
            main(args)
        except SystemExit as exc:
            return exc.code or 0
        return 0

    return run()


# ----------------------------------------------------------------------------- geometry (no optional packages)
def test_frustum_segments_known_answer():
    K = np.array([[2.0, 0, 1.0], [0, 2.0, 1.0], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, 3] = (1.0, 2.0, 3.0)
    seg = sp.frustum_segments(sp.CameraView("cam", K, c2w, width=2, height=2), depth=0.1)
    assert seg.shape == (8, 2, 3)
    np.testing.assert_allclose(seg[:4, 0], np.tile([1.0, 2.0, 3.0], (4, 1)))  # apex = camera centre
    corners = np.array([[-0.05, -0.05, 0.1], [0.05, -0.05, 0.1], [0.05, 0.05, 0.1], [-0.05, 0.05, 0.1]]) + [1, 2, 3]
    np.testing.assert_allclose(seg[:4, 1], corners)  # pixel (0,0) -> ray (-0.5, -0.5, 1) * 0.1, etc.
    np.testing.assert_allclose(seg[4:, 0], corners)
    np.testing.assert_allclose(seg[4:, 1], np.roll(corners, -1, axis=0))  # the rim closes the base
    # a rotated camera: 90 degrees about z turns the camera's +x into world +y
    c2w[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    seg = sp.frustum_segments(sp.CameraView("cam", K, c2w, width=2, height=2), depth=0.1)
    np.testing.assert_allclose(seg[0, 1], np.array([0.05, -0.05, 0.1]) + [1, 2, 3])


def test_densify_and_polyline():
    pts = sp.densify_segments(np.array([[[0, 0, 0], [0.02, 0, 0]]]), spacing=0.005)
    np.testing.assert_allclose(pts[:, 0], [0, 0.005, 0.01, 0.015, 0.02])
    seg = sp.polyline_segments(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]]))
    np.testing.assert_array_equal(seg, [[[0, 0, 0], [1, 0, 0]], [[1, 0, 0], [1, 1, 0]]])


def test_scene_points_are_the_valid_pixels_of_every_camera(ds):
    ep = ds.episode(0)
    xyz, rgb = sp.scene_points(ep, 5)
    expected = []
    for cam in ("front", "side"):
        pm = ep.pointmap(cam, 5).reshape(-1, 3)
        expected.append(pm[np.isfinite(pm).all(1)])
    np.testing.assert_array_equal(xyz, np.concatenate(expected))
    assert rgb.dtype == np.uint8 and rgb.shape == xyz.shape
    sub, sub_rgb = sp.scene_points(ep, 5, max_points=100)
    assert len(sub) == 100
    rows = {tuple(r) for r in np.concatenate([xyz, rgb], 1).tolist()}
    assert all(tuple(r) in rows for r in np.concatenate([sub, sub_rgb], 1).tolist())  # a subset, colours kept
    from geomola.errors import InputError

    with pytest.raises(InputError, match="no camera wrist"):
        sp.scene_points(ep, 5, ["wrist"])


# ----------------------------------------------------------------------------- PLY / GLB (trimesh)
def test_ply_and_glb_read_back(ds, tmp_path):
    trimesh = pytest.importorskip("trimesh", reason="trimesh (the viz extra) is not installed")
    from geomola.eval.scene_export import Z_UP_TO_Y_UP, export_scene, scene_frame

    frame = scene_frame(ds, 0, 6)
    ep = ds.episode(0)
    pose = ep.get("ee_pose")

    ply = trimesh.load(export_scene(ds, 0, 6, tmp_path / "f.ply"))
    n = len(frame.points)
    np.testing.assert_allclose(ply.vertices[:n], frame.points, atol=1e-6)
    np.testing.assert_array_equal(ply.colors[:n, :3], frame.colours)
    # the end-effector marker points are the last ones: arm 1 at frame 6 after arm 1's keyposes
    np.testing.assert_allclose(ply.vertices[-1], pose[6, 1, :3], atol=1e-6)
    np.testing.assert_array_equal(ply.colors[-1, :3], (220, 40, 40))

    glb = trimesh.load(export_scene(ds, 0, 6, tmp_path / "f.glb"))
    assert set(glb.geometry) == {
        "scene_points",
        "frustum_front",
        "frustum_side",
        "ee_path_arm0",
        "ee_path_arm1",
        "keyposes_arm0",
        "keyposes_arm1",
        "ee_arm0",
        "ee_arm1",
    }
    np.testing.assert_allclose(glb.geometry["scene_points"].vertices, frame.points, atol=1e-6)
    np.testing.assert_array_equal(glb.geometry["scene_points"].colors[:, :3], frame.colours)
    np.testing.assert_allclose(glb.graph["scene_points"][0], Z_UP_TO_Y_UP)
    np.testing.assert_allclose(glb.geometry["keyposes_arm0"].vertices, pose[[4, 9, 11], 0, :3], atol=1e-6)
    path = glb.geometry["ee_path_arm1"]
    np.testing.assert_allclose(np.unique(path.vertices, axis=0), np.unique(pose[:, 1, :3], axis=0), atol=1e-6)
    apex = ep.extrinsics("side", 6)[:3, 3]
    assert np.isclose(np.linalg.norm(glb.geometry["frustum_side"].vertices - apex, axis=1), 0, atol=1e-6).any()


def test_export_cli(ds, tmp_path):
    pytest.importorskip("trimesh", reason="trimesh (the viz extra) is not installed")
    import trimesh

    out = tmp_path / "x.glb"
    assert _cli(["export", "glb", str(ds.path), "--episode", "1", "--frame", "3", "--file", str(out)]) == 0
    assert "scene_points" in trimesh.load(out).geometry
    assert (
        _cli(
            [
                "export",
                "ply",
                str(ds.path),
                "--episode",
                "1",
                "--frame",
                "3",
                "--max-points",
                "50",
                "--file",
                str(tmp_path / "x.ply"),
            ]
        )
        == 0
    )
    assert len(trimesh.load(tmp_path / "x.ply").vertices) > 50  # 50 scene points + frusta and paths
    # bad input: a clear error, a non-zero exit, no file
    assert _cli(["export", "ply", str(ds.path), "--episode", "7", "--file", str(tmp_path / "no.ply")]) == 2
    assert _cli(["export", "ply", str(ds.path), "--frame", "99", "--file", str(tmp_path / "no.ply")]) == 1
    assert _cli(["export", "ply", str(tmp_path / "nowhere"), "--file", str(tmp_path / "no.ply")]) == 1
    assert not (tmp_path / "no.ply").exists()


# ----------------------------------------------------------------------------- rerun
def _rows(entry: dict, column: str) -> dict[int, object]:
    """Frame -> value of one column of a read-back entity."""
    return dict(zip(entry["frames"], entry["columns"][column]))


def _unpack(colour: int) -> tuple[int, int, int]:
    """rerun's packed 0xRRGGBBAA colour as (r, g, b)."""
    return (colour >> 24) & 255, (colour >> 16) & 255, (colour >> 8) & 255


def test_recording_holds_points_cameras_paths_gripper_and_instruction(ds, tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk (the viz extra) is not installed")
    from geomola.eval.rerun_view import recorded_frames, recording_contents, write_recording

    ep = ds.episode(0)
    codes = np.arange(ep.length * 4).reshape(ep.length, 4) % 8
    path = write_recording(ds, 0, tmp_path / "ep0.rrd", every=5, codes=codes)
    assert not list(tmp_path.glob(".*tmp"))
    frames = recorded_frames(ep, 5)
    assert frames == [0, 4, 5, 9, 10, 11]  # every 5th frame plus the keyposes 4, 9, 11
    rec = recording_contents(path)

    points = rec["world/points/side"]
    assert sorted(points["frames"]) == frames
    xyz, rgb = sp.scene_points(ep, 9, ["side"])
    got = _rows(points, "Points3D:positions")[9]
    np.testing.assert_allclose(np.array(got), xyz, atol=1e-6)
    colours = np.array([_unpack(c) for c in _rows(points, "Points3D:colors")[9]])
    np.testing.assert_array_equal(colours, rgb)

    c2w = ep.extrinsics("front", 10)
    tf = rec["world/cameras/front"]
    np.testing.assert_allclose(np.array(_rows(tf, "Transform3D:translation")[10]).reshape(3), c2w[:3, 3], atol=1e-6)
    mat = np.array(_rows(tf, "Transform3D:mat3x3")[10]).reshape(3, 3).T  # stored column-major
    np.testing.assert_allclose(mat, c2w[:3, :3], atol=1e-6)
    pin = rec["world/cameras/front/image"]
    K = np.array(_rows(pin, "Pinhole:image_from_camera")[10]).reshape(3, 3).T
    np.testing.assert_allclose(K, ep.intrinsics("front", 10), atol=1e-5)
    assert _rows(pin, "Pinhole:resolution")[10] == [[32.0, 32.0]]

    grip = ep.get("gripper")
    for arm in (0, 1):
        assert _rows(rec[f"gripper/arm{arm}"], "Scalars:scalars") == {t: [float(grip[t, arm])] for t in frames}
        assert rec[f"world/ee/arm{arm}/path"]["static"]
        np.testing.assert_allclose(
            np.array(rec[f"world/ee/arm{arm}/path"]["columns"]["LineStrips3D:strips"][0][0]),
            ep.get("ee_pose")[:, arm, :3],
            atol=1e-6,
        )
    labels = rec["world/ee/arm0/keyposes"]["columns"]["Points3D:labels"][0]
    assert labels == ["key 0: t=4", "key 1: t=9", "key 2: t=11"]
    text = rec["instruction"]["columns"]["TextDocument:text"][0][0]
    assert ep.task in text and ep.instructions[0] in text
    assert _rows(rec["latents/codes"], "TextLog:text")[9] == ["[" + ",".join(map(str, codes[9])) + "]"]
    assert _rows(rec["latents/position_2"], "Scalars:scalars")[4] == [float(codes[4, 2])]


class _FakePolicy:
    """Stands in for geomola.Policy: returns a straight line from the current position, records each call."""

    cameras = ["front"]

    def __init__(self):
        self.calls: list[dict] = []

    def reset(self):
        self.calls.clear()

    def act(self, obs):
        self.calls.append(obs)
        start = obs["ee_state"][:, :3]
        line = start[None] + np.linspace(0, 0.1, 5)[:, None, None] * np.array([1.0, 0, 0])
        return {"position": line, "rotation": np.zeros((5, 2, 4)), "gripper": np.ones((5, 2))}


def test_predicted_keyposes_beside_the_true_ones(ds, tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk (the viz extra) is not installed")
    from geomola.eval.rerun_view import predict_keyposes, query_frames, recording_contents, write_recording

    ep = ds.episode(0)
    assert query_frames(ep) == [(0, 4), (4, 9), (9, 11)]
    policy = _FakePolicy()
    preds = predict_keyposes(policy, ep)
    assert len(policy.calls) == 3
    np.testing.assert_array_equal(policy.calls[1]["ee_state"], ep.get("ee_state", 4))
    assert policy.calls[0]["instruction"] == ep.instructions[0] and "front/pointmap" in policy.calls[0]
    pose = ep.get("ee_pose")[..., :3]
    expected = np.linalg.norm(pose[4] + [0.1, 0, 0] - pose[9], axis=-1) * 1000
    np.testing.assert_allclose(preds[1].error_mm, expected, rtol=1e-5)

    rec = recording_contents(write_recording(ds, 0, tmp_path / "p.rrd", every=100, predictions=preds))
    err = _rows(rec["prediction_error_mm/arm1"], "Scalars:scalars")
    assert sorted(err) == [0, 4, 9]
    assert err[4][0] == pytest.approx(expected[1], rel=1e-5)
    target = _rows(rec["world/ee/arm0/target"], "Points3D:positions")[4]
    np.testing.assert_allclose(np.array(target), pose[9, 0:1], atol=1e-6)
    line = np.array(_rows(rec["world/ee/arm0/predicted"], "LineStrips3D:strips")[9][0])
    np.testing.assert_allclose(line[-1], pose[9, 0] + [0.1, 0, 0], atol=1e-6)


def test_view_cli(ds, tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk (the viz extra) is not installed")
    from geomola.eval.rerun_view import recording_contents

    out = tmp_path / "v.rrd"
    assert _cli(["view", str(ds.path), "--episode", "2", "--max-points", "40", "--every", "3", "--rrd", str(out)]) == 0
    rec = recording_contents(out)
    assert {len(p) for p in rec["world/points/front"]["columns"]["Points3D:positions"]} == {40}
    assert _cli(["view", str(ds.path), "--episode", "3", "--rrd", str(tmp_path / "no.rrd")]) == 2
    assert _cli(["view", str(ds.path), "--cameras", "wrist", "--rrd", str(tmp_path / "no.rrd")]) == 1
    assert not (tmp_path / "no.rrd").exists()


def test_view_cli_with_open3d_clean_and_voxel(ds, tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk (the viz extra) is not installed")
    pytest.importorskip("open3d", reason="open3d-cpu (the viz extra) is not installed")
    from geomola.eval.rerun_view import recording_contents

    out = tmp_path / "c.rrd"
    assert _cli(["view", str(ds.path), "--every", "6", "--clean", "--voxel", "0.05", "--rrd", str(out)]) == 0
    full = sp.scene_points(ds.episode(0), 0, ["front"])[0]
    got = _rows(recording_contents(out)["world/points/front"], "Points3D:positions")[0]
    assert 0 < len(got) < len(full)
    occupied = np.unique(np.floor(np.array(got) / 0.05), axis=0)
    assert len(occupied) >= 0.9 * len(got)  # about one point per 5 cm voxel


def test_failed_recording_leaves_nothing_and_spawn_needs_a_viewer(ds, tmp_path, monkeypatch):
    pytest.importorskip("rerun", reason="rerun-sdk (the viz extra) is not installed")
    from geomola.errors import ConfigError, InputError
    from geomola.eval import rerun_view

    def broken(xyz, rgb):
        raise InputError("x", "filter failed")

    with pytest.raises(InputError, match="filter failed"):
        rerun_view.write_recording(ds, 0, tmp_path / "bad.rrd", point_filter=broken)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="codes for 3 frames"):
        rerun_view.write_recording(ds, 0, tmp_path / "bad.rrd", codes=np.zeros((3, 4), int))

    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(ConfigError, match="no rerun viewer found"):
        rerun_view.spawn_viewer(tmp_path / "x.rrd")
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "rerun").write_text(f'#!/bin/sh\necho "$@" > {tmp_path / "spawned.txt"}\n')
    (fake / "rerun").chmod(0o755)
    monkeypatch.setenv("PATH", str(fake))
    rerun_view.spawn_viewer(tmp_path / "x.rrd").wait(timeout=30)
    assert (tmp_path / "spawned.txt").read_text().strip() == str(tmp_path / "x.rrd")
