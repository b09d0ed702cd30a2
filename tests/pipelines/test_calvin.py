"""The CALVIN converter: the real frame against CALVIN's own geometry, fixtures of every file, bad input."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from typer.testing import CliRunner

import geomola
from geomola.errors import ConfigError, InputError
from geomola.geometry import calvin_deproject_reference, euler_xyz_to_matrix, is_rigid, quat_xyzw_to_matrix
from geomola.pipelines.calvin import (
    DEFAULT_CAMERAS,
    CalvinSource,
    gripper_view_matrix,
    load_pickled_npy,
    read_camera_config,
    static_view_matrix,
)
from geomola.pipelines.driver import ConvertOptions, convert
from geomola.pipelines.keyposes import dda_calvin_keyposes, gripper_stop_keyposes
from tests.conftest import CALVIN_FRAME, require
from tests.fixtures.calvin_writer import TABLE_Z, frame_file, write_calvin_dataset, write_calvin_split

QUIET = ConvertOptions(show_progress=False)
SMALL = dict(static_size=24, gripper_size=12, tactile_size=(8, 6))


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    """Two play episodes of 20 frames, two language segments each, tiny images."""
    return write_calvin_split(
        tmp_path_factory.mktemp("calvin") / "training", n_episodes=2, episode_len=20, segments_per_episode=2, **SMALL
    )


@pytest.fixture(scope="module")
def converted(split, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "ds"
    convert(CalvinSource(), split.path, out, QUIET)
    return geomola.open_dataset(out)


# ---------------------------------------------------------------------------- the real frame


@pytest.fixture(scope="module")
def real_episode(tmp_path_factory):
    """The real CALVIN frame as a one-frame play episode (linked, not copied), opened and decoded."""
    frame = require(CALVIN_FRAME)
    split = tmp_path_factory.mktemp("real") / "training"
    split.mkdir()
    (split / frame.name).symlink_to(frame)
    np.save(split / "ep_start_end_ids.npy", np.array([358482, 358482]))  # a single row may come back 1-D
    source = CalvinSource(segments="play")
    items = source.discover(split)
    opened = source.open_episode(items[0])
    return np.load(frame), opened, source.decode_frames(opened.context, [0])[0], split


def test_real_static_pointmap_equals_calvin_deprojection(real_episode):
    raw, _, frame, _ = real_episode
    ref = calvin_deproject_reference(raw["depth_static"], 10.0, static_view_matrix(DEFAULT_CAMERAS["static"]))
    ours = frame.cameras["static"].world_points()
    assert np.isfinite(ours).all()  # every static pixel sees something nearer than the far plane
    np.testing.assert_allclose(ours, ref, atol=2e-5)
    gref = calvin_deproject_reference(raw["depth_gripper"], 75.0, gripper_view_matrix(raw["robot_obs"]))
    np.testing.assert_allclose(frame.cameras["gripper"].world_points(), gref, atol=2e-5)


def test_real_stored_pointmap_is_the_deprojection_in_float16(real_episode, tmp_path):
    raw, _, _, split = real_episode
    convert(CalvinSource(segments="play"), split, tmp_path / "ds", QUIET)
    ep = geomola.open_dataset(tmp_path / "ds").episode(0)
    ref = calvin_deproject_reference(raw["depth_static"], 10.0, static_view_matrix(DEFAULT_CAMERAS["static"]))
    np.testing.assert_allclose(ep.pointmap("static")[0].astype(np.float64), ref, atol=2e-3)  # float16 spacing near 1 m
    assert ep.record.task == "play" and ep.record.instructions == [] and not ep.record.has_lang_embedding


def _table_height(points: np.ndarray) -> float:
    """The most common height between 0.3 and 0.6 m (1 mm bins): the table plane."""
    z = points[..., 2].ravel()
    z = z[np.isfinite(z)]
    counts, edges = np.histogram(z, bins=np.arange(0.3, 0.6, 0.001))
    return float(edges[counts.argmax()] + 0.0005)


def test_real_static_and_gripper_cameras_agree_on_the_table(real_episode):
    _, _, frame, _ = real_episode
    static, gripper = (
        _table_height(frame.cameras["static"].world_points()),
        _table_height(frame.cameras["gripper"].world_points()),
    )
    assert static == pytest.approx(0.44, abs=0.01)
    assert abs(static - gripper) < 0.01


def test_real_blocks_land_on_points_of_their_colour(real_episode):
    raw, _, frame, _ = real_episode
    pts = frame.cameras["static"].world_points().reshape(-1, 3)
    r, g, b = frame.cameras["static"].rgb.reshape(-1, 3).astype(int).T
    colours = {
        "red": (r > 120) & (g < 60) & (b < 60),
        "blue": (b > 120) & (r < 60) & (g < 60),
        "pink": (r > 120) & (b > 120) & (g < 80),
    }
    blocks = {
        name: raw["scene_obs"][6 + 6 * i : 9 + 6 * i] for i, name in enumerate(("red", "blue", "pink"))
    }  # scene D order
    for name, centre in blocks.items():
        own = pts[colours[name]]
        near = own[np.linalg.norm(own - centre, axis=1) < 0.1]
        assert len(near) > 20
        assert np.linalg.norm(near.mean(0) - centre) < 0.02  # the visible faces' centroid
        assert np.linalg.norm(own - centre, axis=1).min() < 0.025  # the block's half size
        for other, other_centre in blocks.items():
            if other != name:
                assert np.linalg.norm(near.mean(0) - other_centre) > 0.05


def test_real_gripper_camera_rides_on_the_tcp(real_episode):
    raw, opened, frame, _ = real_episode
    c2w = frame.cameras["gripper"].extrinsics
    assert is_rigid(c2w)
    tcp = raw["robot_obs"][:3]
    assert 0.1 < np.linalg.norm(c2w[:3, 3] - tcp) < 0.2  # mounted 14 cm up and 10 cm back
    # The camera looks down, towards the table below the gripper.
    assert c2w[2, 2] < -0.5
    np.testing.assert_allclose(
        quat_xyzw_to_matrix(opened.context.ee_pose[0, 0, 3:]), euler_xyz_to_matrix(raw["robot_obs"][3:6]), atol=1e-9
    )
    assert opened.context.gripper[0, 0] == 1.0 and opened.context.gripper_raw[0, 0] == 1.0  # +1 = open


# ---------------------------------------------------------------------------- fixtures


def test_language_segments_become_episodes(split, converted):
    ds = converted
    assert ds.manifest.source == "calvin" and ds.manifest.fps == 30.0
    assert ds.num_episodes == len(split.segments) == 4
    assert ds.manifest.keypose_method.name == "dda_calvin" and ds.manifest.keypose_method.params == {
        "top_fraction": 0.2,
        "min_gap": 5,
    }
    assert ds.manifest.extras == {"actions": [7], "rel_actions": [7], "robot_obs": [15], "scene_obs": [24]}
    assert [c.name for c in ds.manifest.cameras] == ["static", "gripper"]
    for i, (start, end, task, text) in enumerate(split.segments):
        ep = ds.episode(i)
        assert len(ep) == end - start + 1
        assert ep.record.task == task and ep.record.instructions == [text]
        np.testing.assert_array_equal(ep.lang_embedding, split.embeddings[i, 0])
        assert ep.record.extra["split"] == "training" and ep.record.extra["scene"] == "calvin_scene_D"
        assert (ep.record.extra["frame_start"], ep.record.extra["frame_end"]) == (start, end)
        robot = np.stack([np.load(frame_file(split.path, f))["robot_obs"] for f in range(start, end + 1)])
        np.testing.assert_allclose(ep.get("extras/robot_obs"), robot, rtol=1e-6)
        np.testing.assert_allclose(ep.get("gripper")[:, 0], (robot[:, 14] + 1) / 2)
        np.testing.assert_allclose(ep.get("gripper_raw")[:, 0], robot[:, 14])
        np.testing.assert_allclose(ep.get("joints"), robot[:, 7:14], rtol=1e-6)
        np.testing.assert_allclose(ep.get("ee_pose")[:, 0, :3], robot[:, :3], rtol=1e-6)


def test_fixture_pointmaps_put_the_table_where_it_is(converted):
    ep = converted.episode(1)
    for cam in ("static", "gripper"):
        pm = ep.pointmap(cam).astype(np.float64)
        valid = np.isfinite(pm).all(-1)
        assert valid.mean() > 0.5
        np.testing.assert_allclose(pm[valid][:, 2], TABLE_Z, atol=2e-3)
        assert is_rigid(ep.extrinsics(cam).astype(np.float64), atol=1e-3).all()
    # The gripper camera moves with the TCP, the static one does not.
    assert np.abs(np.diff(ep.extrinsics("gripper")[:, :3, 3], axis=0)).max() > 1e-3
    assert np.abs(np.diff(ep.extrinsics("static"), axis=0)).max() == 0


def test_play_segments_six_digit_names_and_unsorted_ids(tmp_path):
    fx = write_calvin_split(tmp_path / "training", n_episodes=3, episode_len=6, digits=6, first_frame=1000, **SMALL)
    source = CalvinSource(segments="play")
    items = source.discover(fx.path)
    assert [(it.info["start"], it.info["end"]) for it in items] == fx.episodes  # sorted by start
    assert items[0].info["digits"] == 6
    convert(source, fx.path, tmp_path / "ds", QUIET)
    ds = geomola.open_dataset(tmp_path / "ds")
    assert ds.num_episodes == 3 and ds.num_frames == 18
    assert all(e.extra["kind"] == "play" and e.task == "play" for e in ds.episodes)


def test_tasks_filter_and_unknown_task(split):
    items = CalvinSource(tasks=["move_slider_left"]).discover(split.path)
    assert [it.info["task"] for it in items] == ["move_slider_left"]
    with pytest.raises(ConfigError, match="not found in the annotations"):
        CalvinSource(tasks=["fly_away"]).discover(split.path)
    with pytest.raises(ConfigError, match="play episodes have no task"):
        CalvinSource(segments="play", tasks=["open_drawer"])


def test_dataset_root_records_the_split(tmp_path):
    root = write_calvin_dataset(tmp_path / "task_D_D", n_train=1, n_val=1, episode_len=5, **SMALL)
    items = CalvinSource().discover(root)
    assert [it.info["split"] for it in items] == ["training", "validation"]
    assert items[0].info["scene"] == "calvin_scene_D" and items[1].info["scene"] is None


def test_camera_config_from_merged_config_else_defaults(tmp_path, split):
    cams = read_camera_config(split.path)
    assert (cams["static"].height, cams["gripper"].width) == (24, 12)
    assert cams["static"].look_from == DEFAULT_CAMERAS["static"].look_from and cams["gripper"].fov == 75.0
    (tmp_path / "bare").mkdir()
    assert read_camera_config(tmp_path / "bare") == DEFAULT_CAMERAS


def test_default_cameras_without_merged_config(tmp_path):
    fx = write_calvin_split(tmp_path / "training", n_episodes=1, episode_len=3, merged_config=False)
    convert(CalvinSource(cameras=["static"], image_size=(50, 50)), fx.path, tmp_path / "ds", QUIET)
    ep = geomola.open_dataset(tmp_path / "ds").episode(0)
    assert ep.rgb("static").shape == (3, 50, 50, 3)
    assert ep.intrinsics("static")[0, 0, 0] == pytest.approx(1143.005 / 4, abs=1e-2)


def test_gripper_stop_keyposes_option(split, tmp_path):
    convert(CalvinSource(keyposes="gripper-stop"), split.path, tmp_path / "ds", QUIET)
    ds = geomola.open_dataset(tmp_path / "ds")
    assert ds.manifest.keypose_method.name == "gripper_stop"
    for i in range(ds.num_episodes):
        ep = ds.episode(i)
        assert ep.record.keyposes[-1] == len(ep) - 1


# ---------------------------------------------------------------------------- keypose heuristics


def test_dda_keyposes_hand_built_trajectory():
    # Straight along x for frames 0..10, then along y: the corner at frame 10 is the one acceleration peak.
    pos = np.zeros((21, 3))
    pos[:11, 0] = np.arange(11) * 0.25  # binary-exact steps: no rounding noise makes spurious peaks
    pos[11:, 0] = 2.5
    pos[11:, 1] = np.arange(1, 11) * 0.25
    grip = np.ones(21)
    grip[15:] = -1  # closes at frame 15
    # Accelerations: 0.25 at frame 0 (not interior), 0.25 sqrt(2) at the corner, 0 elsewhere.
    assert dda_calvin_keyposes(pos, grip) == [10, 14, 15, 20]
    assert dda_calvin_keyposes(pos, np.ones(21)) == [10, 20]
    # Two peaks 3 frames apart: thinning keeps the first only.
    wiggle = pos.copy()
    wiggle[13, 2] = 0.5
    assert 13 not in dda_calvin_keyposes(wiggle, np.ones(21), min_gap=5)


def test_gripper_stop_keyposes_union_of_arms():
    T = 30
    g = np.ones((T, 2))
    g[12:, 0] = 0.0  # left closes at 12
    g[20:, 1] = 0.2  # right closes at 20
    v = np.ones((T, 2, 6))
    v[:3] = 0.0  # initial rest: not a stop
    v[6:9, 0] = 0.0  # left pauses at 6 (far from any change)
    v[22:25, 1] = 0.0  # right pauses at 22: 2 frames after its change, dropped
    assert gripper_stop_keyposes(g, v) == [6, 12, 20, 29]
    assert gripper_stop_keyposes(g, v, min_gap=1) == [6, 12, 20, 22, 29]


# ---------------------------------------------------------------------------- bad input


def test_folder_without_lang_annotations_suggests_play(tmp_path):
    fx = write_calvin_split(tmp_path / "training", n_episodes=1, episode_len=4, lang=False, **SMALL)
    with pytest.raises(InputError, match="--segments play") as err:
        convert(CalvinSource(), fx.path, tmp_path / "ds", QUIET)
    assert "auto_lang_ann.npy" in str(err.value)
    assert not (tmp_path / "ds").exists()


def test_missing_frame_names_the_file_and_skip_records_it(tmp_path):
    fx = write_calvin_split(tmp_path / "training", n_episodes=2, episode_len=6, **SMALL)
    gone = frame_file(fx.path, fx.episodes[0][0] + 3)
    gone.unlink()
    with pytest.raises(InputError, match="is missing") as err:
        convert(CalvinSource(), fx.path, tmp_path / "ds", QUIET)
    assert gone.name in str(err.value)
    assert not (tmp_path / "ds").exists()
    manifest = convert(CalvinSource(), fx.path, tmp_path / "ds", ConvertOptions(show_progress=False, on_error="skip"))
    assert manifest.num_episodes == 1 and len(manifest.skipped) == 1
    assert gone.name in manifest.skipped[0].reason


def test_frame_with_wrong_shape(tmp_path):
    fx = write_calvin_split(tmp_path / "training", n_episodes=2, episode_len=5, **SMALL)
    bad = frame_file(fx.path, fx.episodes[1][0] + 2)
    arrays = dict(np.load(bad))
    arrays["rgb_static"] = np.zeros((10, 10, 3), np.uint8)
    np.savez_compressed(bad, **arrays)
    with pytest.raises(InputError, match=r"rgb_static is uint8 \(10, 10, 3\), expected uint8 \(24, 24, 3\)") as err:
        convert(CalvinSource(), fx.path, tmp_path / "ds", QUIET)
    assert bad.name in str(err.value) and not (tmp_path / "ds").exists()
    manifest = convert(
        CalvinSource(), fx.path, tmp_path / "ds", ConvertOptions(show_progress=False, on_error="skip", jobs=2)
    )
    assert manifest.num_episodes == 1 and bad.name in manifest.skipped[0].reason
    arrays["rgb_static"] = np.zeros((24, 24, 3), np.uint8)
    arrays["robot_obs"] = np.zeros(14)
    np.savez_compressed(bad, **arrays)
    with pytest.raises(InputError, match=r"robot_obs has shape \(14,\), expected \(15,\)"):
        CalvinSource().open_episode(CalvinSource().discover(fx.path)[1])


def test_pickled_npy_loader_refuses_code(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("owned",))

    path = tmp_path / "auto_lang_ann.npy"
    np.save(path, np.array({"language": Evil()}, dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="refused global builtins.print"):
        load_pickled_npy(path)
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(InputError, match="cannot be read"):
        load_pickled_npy(path)


def test_omegaconf_lists_come_back_plain(tmp_path, monkeypatch):
    import sys
    import types

    listconfig, nodes = types.ModuleType("omegaconf.listconfig"), types.ModuleType("omegaconf.nodes")

    class AnyNode:
        def __init__(self, value):
            self._val = value

    class ListConfig:
        def __init__(self, items):
            self._content = [AnyNode(v) for v in items]
            self._metadata = None

    AnyNode.__module__, AnyNode.__qualname__, nodes.AnyNode = "omegaconf.nodes", "AnyNode", AnyNode
    ListConfig.__module__, ListConfig.__qualname__, listconfig.ListConfig = (
        "omegaconf.listconfig",
        "ListConfig",
        ListConfig,
    )
    monkeypatch.setitem(sys.modules, "omegaconf", types.ModuleType("omegaconf"))
    monkeypatch.setitem(sys.modules, "omegaconf.listconfig", listconfig)
    monkeypatch.setitem(sys.modules, "omegaconf.nodes", nodes)
    path = tmp_path / "embeddings.npy"
    np.save(
        path, np.array({"ann": ListConfig(["open the drawer", "push the button"])}, dtype=object), allow_pickle=True
    )
    monkeypatch.delitem(sys.modules, "omegaconf.listconfig")  # the reader must not need OmegaConf
    assert load_pickled_npy(path) == {"ann": ["open the drawer", "push the button"]}


def test_source_pickles_without_its_annotation_cache(split):
    source = CalvinSource()
    source.discover(split.path)
    assert source._annotations
    assert pickle.loads(pickle.dumps(source))._annotations == {}


# ---------------------------------------------------------------------------- CLI


def test_cli_convert_calvin_end_to_end(split, tmp_path):
    from geomola.cli.app import app

    runner = CliRunner()
    out = tmp_path / "ds"
    r = runner.invoke(
        app,
        [
            "convert",
            "calvin",
            str(split.path),
            str(out),
            "--tasks",
            "open_drawer,turn_on_lightbulb",
            "--jobs",
            "2",
            "--keyposes",
            "gripper-stop",
        ],
    )
    assert r.exit_code == 0, r.output
    ds = geomola.open_dataset(out)
    assert sorted({e.task for e in ds.episodes}) == ["open_drawer", "turn_on_lightbulb"]
    assert ds.manifest.conversion["options"]["tasks"] == ["open_drawer", "turn_on_lightbulb"]
    r = runner.invoke(app, ["convert", "calvin", str(split.path), str(tmp_path / "x"), "--segments", "nonsense"])
    assert r.exit_code == 2 and "'nonsense' is not one of" in " ".join(r.output.split())
    assert not (tmp_path / "x").exists()


def test_cli_missing_lang_exits_nonzero(tmp_path):
    import subprocess
    import sys

    fx = write_calvin_split(tmp_path / "training", n_episodes=1, episode_len=3, lang=False, **SMALL)
    proc = subprocess.run(
        [sys.executable, "-m", "geomola.cli.app", "convert", "calvin", str(fx.path), str(tmp_path / "o")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 1 and "--segments play" in proc.stderr
    assert not (tmp_path / "o").exists()
