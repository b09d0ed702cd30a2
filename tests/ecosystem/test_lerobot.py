"""LeRobot datasets: v3.0 export layout, round trips ours -> LeRobot -> ours, readers that are not ours, v2.1 input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow", reason="pyarrow is not installed (pip install 'geomola[ecosystem]')")
pytest.importorskip("pandas", reason="pandas is not installed (pip install 'geomola[ecosystem]')")
pytest.importorskip("imageio_ffmpeg", reason="imageio-ffmpeg is not installed (pip install 'geomola[ecosystem]')")

import pyarrow.parquet as pq

import geomola
from geomola.data import lerobot_format as lf
from geomola.data.lerobot_export import export_lerobot
from geomola.data.validate import validate_dataset
from geomola.data.video import read_mp4
from geomola.errors import InputError
from geomola.geometry import backproject_np
from geomola.pipelines.driver import ConvertOptions, convert
from geomola.pipelines.lerobot import LeRobotSource
from tests.fixtures import lerobot_writer
from tests.fixtures.synthetic import write_synthetic_dataset

ARRAYS = ("ee_pose", "gripper", "gripper_raw", "joints")
OPTS = ConvertOptions(show_progress=False)


@pytest.fixture(scope="module")
def ours(tmp_path_factory) -> Path:
    """Two arms, two cameras, 3 episodes of 12 frames."""
    return write_synthetic_dataset(
        tmp_path_factory.mktemp("lr") / "ds", n_episodes=3, length=12, cameras=("front", "wrist"), n_arms=2
    )


@pytest.fixture(scope="module")
def exported(ours, tmp_path_factory) -> Path:
    dest = tmp_path_factory.mktemp("lr") / "lerobot"
    export_lerobot(ours, dest, episodes_per_file=2)  # two data files and two mp4 files per camera
    return dest


def _assert_same_episodes(a, b, cameras, pointmaps=True):
    assert len(a) == len(b)
    for i in range(len(a)):
        ea, eb = a.episode(i), b.episode(i)
        for name in ARRAYS:
            np.testing.assert_array_equal(ea.get(name), eb.get(name), err_msg=name)
        for cam in cameras:
            for field in ("rgb", "intrinsics", "extrinsics", *(("pointmap",) if pointmaps else ())):
                np.testing.assert_array_equal(
                    ea.get(f"{cam}/{field}"), eb.get(f"{cam}/{field}"), err_msg=f"{cam}/{field}"
                )
        assert (ea.task, ea.instructions, ea.record.variation, ea.record.keyposes) == (
            eb.task,
            eb.instructions,
            eb.record.variation,
            eb.record.keyposes,
        )


def test_export_has_the_v3_layout(ours, exported):
    ds = geomola.open_dataset(ours)
    info = json.loads((exported / lf.INFO_PATH).read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 3 and info["total_frames"] == 36
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    feats = info["features"]
    assert feats["observation.images.front"]["dtype"] == "video" and feats["observation.images.front"]["shape"] == [
        32,
        32,
        3,
    ]
    assert feats["observation.pointmap.wrist"] == {
        "dtype": "float32",
        "shape": [32, 32, 3],
        "names": ["height", "width", "xyz"],
    }
    assert feats["observation.state"]["shape"] == [16] and feats["action"]["shape"] == [16]
    assert not any("/" in k for k in feats)
    assert info["geomola"]["manifest"]["n_arms"] == 2
    # frames: two files (episodes 0-1, then 2), one row per frame, global index contiguous
    files = sorted((exported / "data").glob("*/*.parquet"))
    assert [f.name for f in files] == ["file-000.parquet", "file-001.parquet"]
    rows = pa.concat_tables(
        [pq.read_table(f, columns=["index", "episode_index", "frame_index", "timestamp"]) for f in files]
    ).to_pydict()
    assert rows["index"] == list(range(36)) and rows["episode_index"] == [e for e in range(3) for _ in range(12)]
    np.testing.assert_allclose(rows["timestamp"][:12], np.arange(12) / 10.0, rtol=1e-6)
    # episodes table: where each episode's frames and video segments lie
    eps = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert eps["dataset_from_index"] == [0, 12, 24] and eps["dataset_to_index"] == [12, 24, 36]
    assert eps["data/file_index"] == [0, 0, 1]
    assert eps["videos/observation.images.front/from_timestamp"] == [0.0, 1.2, 0.0]
    assert eps["tasks"][0] == [ds.episodes[0].instructions[0]]
    tasks = pq.read_table(exported / lf.TASKS_PATH).to_pandas()
    assert list(tasks.index) == list(dict.fromkeys(r.instructions[0] for r in ds.episodes)) and list(
        tasks["task_index"]
    ) == [0, 1]
    # the second episode's video segment starts at frame 12 of file-000.mp4 and holds its RGB exactly
    mp4 = exported / "videos/observation.images.front/chunk-000/file-000.mp4"
    np.testing.assert_array_equal(read_mp4(mp4, 12, 12, 10.0, (32, 32)), ds.episode(1).rgb("front"))
    with pytest.raises(InputError, match="frames 20..27"):
        read_mp4(mp4, 20, 8, 10.0, (32, 32))  # the file holds 24 frames
    # stats: per channel for images (3, 1, 1) in [0, 1], per entry for vectors
    stats = json.loads((exported / lf.STATS_PATH).read_text())
    assert np.shape(stats["observation.images.front"]["mean"]) == (3, 1, 1)
    state = np.concatenate([ds.episode(i).get("ee_state").reshape(12, -1) for i in range(3)])
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), atol=1e-5)
    np.testing.assert_allclose(stats["observation.state"]["max"], state.max(0), atol=1e-6)
    assert stats["observation.state"]["count"] == [36]


def test_round_trip_gives_the_same_arrays(ours, exported, tmp_path):
    convert(LeRobotSource(), exported, tmp_path / "back", OPTS)
    a, b = geomola.open_dataset(ours), geomola.open_dataset(tmp_path / "back")
    assert [c.model_dump() for c in a.manifest.cameras] == [c.model_dump() for c in b.manifest.cameras]
    assert b.manifest.keypose_method == a.manifest.keypose_method and b.manifest.source == "lerobot"
    _assert_same_episodes(a, b, ["front", "wrist"])


def test_action_is_the_next_state(ours, exported):
    t = pq.read_table(
        exported / "data/chunk-000/file-000.parquet", columns=["observation.state", "action", "episode_index"]
    ).to_pydict()
    state, action = np.array(t["observation.state"][:12]), np.array(t["action"][:12])
    np.testing.assert_array_equal(action[:-1], state[1:])
    np.testing.assert_array_equal(action[-1], state[-1])


def test_lossy_video_keeps_geometry_exact(ours, tmp_path):
    export_lerobot(ours, tmp_path / "h264", codec="h264")
    convert(LeRobotSource(), tmp_path / "h264", tmp_path / "back", OPTS)
    a, b = geomola.open_dataset(ours), geomola.open_dataset(tmp_path / "back")
    np.testing.assert_array_equal(a.episode(0).pointmap("front"), b.episode(0).pointmap("front"))
    diff = np.abs(a.episode(0).rgb("front").astype(int) - b.episode(0).rgb("front").astype(int))
    assert 0 < diff.mean() < 6  # lossy, but the same images


def _hf_features(features: dict):
    """LeRobot's mapping of info.json features to `datasets` features (written here from its documented rules)."""
    import datasets

    out = {}
    for key, ft in features.items():
        shape = tuple(ft["shape"])
        if ft["dtype"] == "video":
            continue
        if shape == (1,):
            out[key] = datasets.Value(ft["dtype"])
        elif len(shape) == 1:
            out[key] = datasets.Sequence(length=shape[0], feature=datasets.Value(ft["dtype"]))
        else:
            out[key] = getattr(datasets, f"Array{len(shape)}D")(shape=shape, dtype=ft["dtype"])
    return datasets.Features(out)


def test_hugging_face_datasets_and_pyav_read_the_export(ours, exported):
    """The readers LeRobot itself is built on: `datasets` for the frames, PyAV for the videos."""
    datasets = pytest.importorskip(
        "datasets", reason="`datasets` is not installed (pip install 'geomola[ecosystem-check]')"
    )
    av = pytest.importorskip("av", reason="PyAV is not installed (pip install 'geomola[ecosystem-check]')")
    info = json.loads((exported / lf.INFO_PATH).read_text())
    hf = datasets.Dataset.from_parquet(
        [str(p) for p in sorted((exported / "data").glob("*/*.parquet"))], features=_hf_features(info["features"])
    )
    ds = geomola.open_dataset(ours)
    assert len(hf) == 36
    row = hf.with_format("numpy")[15]  # episode 1, frame 3
    ep = ds.episode(1)
    np.testing.assert_array_equal(row["observation.pointmap.wrist"], ep.pointmap("wrist", 3))
    np.testing.assert_array_equal(row["observation.extrinsics.front"], ep.extrinsics("front", 3))
    np.testing.assert_array_equal(row["observation.state"], ep.get("ee_state", 3).reshape(-1))
    eps = datasets.Dataset.from_parquet(str(exported / "meta/episodes/chunk-000/file-000.parquet"))
    start = eps[1]["videos/observation.images.wrist/from_timestamp"]
    mp4 = exported / info["video_path"].format(video_key="observation.images.wrist", chunk_index=0, file_index=0)
    with av.open(str(mp4)) as container:
        stream = container.streams.video[0]
        frames = [
            f
            for f in container.decode(stream)
            if abs(float(f.pts * stream.time_base) - (start + 3 / info["fps"])) < 0.5 / info["fps"]
        ]
        assert len(frames) == 1
        np.testing.assert_array_equal(frames[0].to_ndarray(format="rgb24"), ep.rgb("wrist", 3))


def test_lerobot_reads_the_export(exported):
    """LeRobot's own LeRobotDatasetMetadata and LeRobotDataset, where lerobot installs."""
    try:
        from lerobot.datasets.lerobot_dataset import (
            LeRobotDataset,
            LeRobotDatasetMetadata,
        )
    except Exception as exc:  # noqa: BLE001 - lerobot 0.4 needs torch < 2.11 and a CPU torchvision, absent here
        pytest.skip(
            f"lerobot cannot be imported here ({type(exc).__name__}: {exc}); the pyarrow, datasets and PyAV checks stand in"
        )
    meta = LeRobotDatasetMetadata("local/geomola", root=exported)
    assert (meta.total_episodes, meta.total_frames, meta.fps) == (3, 36, 10.0)
    assert meta.video_keys == ["observation.images.front", "observation.images.wrist"]
    ds = LeRobotDataset("local/geomola", root=exported, download_videos=False)
    assert len(ds.hf_dataset) == 36


def test_rgb_only_dataset_converts_and_says_what_it_lacks(ours, exported, tmp_path):
    generic = tmp_path / "generic"
    shutil.copytree(exported, generic)
    info = json.loads((generic / lf.INFO_PATH).read_text())
    del info["geomola"]  # no longer ours: LeRobot features only
    (generic / lf.INFO_PATH).write_text(json.dumps(info))
    with pytest.raises(InputError, match="--rgb-only"):
        convert(LeRobotSource(), generic, tmp_path / "refused", OPTS)
    src = LeRobotSource(rgb_only=True)
    convert(src, generic, tmp_path / "rgb", OPTS)
    ds = geomola.open_dataset(tmp_path / "rgb")
    assert [c.has_depth for c in ds.manifest.cameras] == [False, False]
    assert any("end-effector" in s for s in ds.manifest.conversion["options"]["lacks"])
    assert "depth of camera 'front' (RGB only: no pointmaps)" in ds.episodes[0].extra["lacks"]
    ep = ds.episode(1)
    np.testing.assert_array_equal(ep.rgb("front"), geomola.open_dataset(ours).episode(1).rgb("front"))
    assert np.isnan(ep.intrinsics("front")).all()
    assert validate_dataset(tmp_path / "rgb") == []  # an uncalibrated RGB-only camera is sound
    np.testing.assert_array_equal(
        ep.get("extras/action"), pq.read_table(generic / "data/chunk-000/file-000.parquet").to_pydict()["action"][12:24]
    )


def test_v21_with_depth_and_a_calibration_file(tmp_path):
    raw = tmp_path / "v21"
    truth = lerobot_writer.write_v21(raw)
    with pytest.raises(InputError, match="--calibration"):
        convert(LeRobotSource(), raw, tmp_path / "nocal", OPTS)
    assert not (tmp_path / "nocal").exists()
    cal = lerobot_writer.calibration_json(tmp_path / "cal.json")
    src = LeRobotSource(calibration=cal)
    convert(src, raw, tmp_path / "out", OPTS)
    ds = geomola.open_dataset(tmp_path / "out")
    K, c2w = lerobot_writer.camera()
    assert ds.manifest.fps == 10 and ds.manifest.joint_dim == 6 and ds.manifest.extras == {"action": [6]}
    for e in (0, 1):
        ep = ds.episode(e)
        np.testing.assert_array_equal(ep.rgb("front"), truth[e]["rgb"])
        expected = (
            np.stack([backproject_np(d, K, c2w) for d in truth[e]["depth"]]).astype(np.float16).astype(np.float32)
        )
        np.testing.assert_allclose(ep.pointmap("front"), expected, atol=2e-3, equal_nan=True)
        np.testing.assert_array_equal(ep.get("joints"), truth[e]["state"])
        np.testing.assert_array_equal(ep.get("extras/action"), truth[e]["action"])
        np.testing.assert_allclose(ep.intrinsics("front")[0], K, rtol=1e-6)
    assert ds.episode(1).instructions == ["lift the box"]


def test_depth_video_with_a_depth_scale(tmp_path):
    raw = tmp_path / "v21depthvideo"
    truth = lerobot_writer.write_v21(raw, video=True, depth_video=True, n_episodes=1)
    cal = lerobot_writer.calibration_json(tmp_path / "cal.json")
    convert(LeRobotSource(calibration=cal, depth_scale=0.01), raw, tmp_path / "out", OPTS)
    ep = geomola.open_dataset(tmp_path / "out").episode(0)
    K, c2w = lerobot_writer.camera()
    expected = np.stack([backproject_np(d, K, c2w) for d in truth[0]["depth"]]).astype(np.float16).astype(np.float32)
    np.testing.assert_allclose(ep.pointmap("front"), expected, atol=2e-3, equal_nan=True)
    np.testing.assert_array_equal(ep.rgb("front"), truth[0]["rgb"])


def test_v21_videos_and_end_effector_states(tmp_path):
    raw = tmp_path / "v21video"
    truth = lerobot_writer.write_v21(raw, video=True, with_depth=False)
    convert(LeRobotSource(rgb_only=True, ee_key="observation.ee_state"), raw, tmp_path / "out", OPTS)
    ds = geomola.open_dataset(tmp_path / "out")
    assert ds.manifest.keypose_method.name == "gripper_change_and_last"
    for e in (0, 1):
        ep = ds.episode(e)
        np.testing.assert_array_equal(ep.rgb("front"), truth[e]["rgb"])  # per-episode mp4 of v2.1
        np.testing.assert_array_equal(ep.get("ee_pose")[:, 0], truth[e]["ee"][:, :7])
        np.testing.assert_array_equal(ep.get("gripper")[:, 0], truth[e]["ee"][:, 7])
        assert list(ep.keyposes) == [2, 4]  # the gripper closes at frame 2; the last frame
    assert not any("end-effector" in s for s in ds.manifest.conversion["options"]["lacks"])
    with pytest.raises(InputError, match="no feature 'observation.ee'"):
        convert(LeRobotSource(rgb_only=True, ee_key="observation.ee"), raw, tmp_path / "bad", OPTS)


def test_bad_inputs_name_the_file(tmp_path, ours, exported):
    with pytest.raises(InputError, match="meta/info.json is missing"):
        LeRobotSource().discover(tmp_path)
    broken = tmp_path / "broken"
    shutil.copytree(exported, broken)
    data = broken / "data/chunk-000/file-000.parquet"
    data.write_bytes(data.read_bytes()[:200])
    with pytest.raises(InputError, match="file-000.parquet.*cannot be read as parquet"):
        convert(LeRobotSource(), broken, tmp_path / "out", OPTS)
    assert not (tmp_path / "out").exists()
    with pytest.raises(InputError, match="already exists"):
        export_lerobot(ours, exported)


@pytest.mark.parametrize("shape", [(5,), (5, 3), (5, 2, 3), (5, 4, 2, 3)])
def test_arrow_columns_round_trip(shape):
    from geomola.data.arrow_columns import arrow_column, column_values

    x = np.arange(np.prod(shape), dtype=np.float32).reshape(shape)
    x.flat[1] = np.nan
    col = arrow_column(x)
    assert len(col) == 5
    np.testing.assert_array_equal(column_values(col), x)
    ragged = pa.array([[1.0, 2.0], [3.0]])
    assert column_values(ragged) == [[1.0, 2.0], [3.0]]  # not one array: Python lists


def test_a_dataset_written_by_lerobot(tmp_path):
    """Files that LeRobot's own writer made (tests/fixtures/lerobot_v3_by_lerobot/README.md gives the values)."""
    raw = Path(__file__).resolve().parents[1] / "fixtures" / "lerobot_v3_by_lerobot"
    src = LeRobotSource(rgb_only=True)
    convert(src, raw, tmp_path / "out", OPTS)
    ds = geomola.open_dataset(tmp_path / "out")
    assert ds.manifest.fps == 10 and len(ds) == 2 and [e.task for e in ds.episodes] == ["push", "lift"]
    for e in range(2):
        ep = ds.episode(e)
        t = np.arange(7, dtype=np.float32)
        np.testing.assert_array_equal(ep.get("joints"), np.repeat((t + 10 * e)[:, None], 6, 1))
        np.testing.assert_array_equal(ep.get("extras/action"), np.repeat((t + 0.5)[:, None], 6, 1))
        img = np.zeros((7, 24, 32, 3), np.uint8)
        img[..., 0], img[..., 1] = (30 * t)[:, None, None], 100 + 50 * e
        img[:, 4:12, 8:20, 2] = 200
        assert np.abs(ep.rgb("front").astype(int) - img).mean() < 4  # AV1 is lossy; frames in the right order
    assert "depth of camera 'front' (RGB only: no pointmaps)" in src.lacks
