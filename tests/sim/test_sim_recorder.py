"""The recorder writes ALOHA HDF5 files in exactly the FORMATS.md layout, plus calibration and instructions."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

pytest.importorskip("mujoco", reason="mujoco is not installed (pip install 'geomola[sim]')")
pytest.importorskip("gym_aloha", reason="gym-aloha is not installed (pip install 'geomola[sim]')")

import h5py  # noqa: E402

from geomola.errors import ConfigError  # noqa: E402
from geomola.sim import recorder  # noqa: E402
from geomola.sim.aloha_env import TASKS  # noqa: E402
from geomola.sim.calibration import AlohaCalibration  # noqa: E402

pytestmark = pytest.mark.sim

H, W = 48, 64
FRAMES = TASKS["transfer-cube"].episode_steps // 2  # 25 fps of 50 Hz control
LAYOUT = {
    "action": ((FRAMES, 14), np.float32),
    "observations/qpos": ((FRAMES, 14), np.float32),
    "observations/qvel": ((FRAMES, 14), np.float32),
    "observations/ee_pose": ((FRAMES, 2, 7), np.float32),
    "observations/images/top": ((FRAMES, H, W, 3), np.uint8),
    "observations/images/top_depth": ((FRAMES, H, W), np.float32),
}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, gl_ok):
    out = tmp_path_factory.mktemp("aloha_sim")
    t0 = time.perf_counter()
    summary = recorder.record(out, task="transfer-cube", episodes=1, seed=5, height=H, width=W, fps=25)
    return out, summary, time.perf_counter() - t0


def _datasets(f: h5py.File) -> dict:
    found = {}

    def visit(name: str, obj) -> None:  # returning non-None would stop the walk
        if isinstance(obj, h5py.Dataset):
            found[name] = obj

    f.visititems(visit)
    return found


def test_episode_file_has_exactly_the_aloha_layout(recorded):
    out, summary, _ = recorded
    assert [p.name for p in summary.written] == ["episode_0.hdf5"]
    with h5py.File(out / "episode_0.hdf5", "r") as f:
        found = _datasets(f)
        assert set(found) == set(LAYOUT)
        for name, (shape, dtype) in LAYOUT.items():
            assert found[name].shape == shape, name
            assert found[name].dtype == dtype, name
        assert bool(f.attrs["sim"]) is True
        assert int(f.attrs["reward"]) == summary.results[0].final_reward
        assert int(f.attrs["max_reward"]) == 4 and bool(f.attrs["success"])
        assert int(f.attrs["seed"]) == 5 and f.attrs["task"] == "transfer-cube" and int(f.attrs["fps"]) == 25


def test_episode_contents_are_consistent(recorded):
    out, _, _ = recorded
    with h5py.File(out / "episode_0.hdf5", "r") as f:
        qpos, action = f["observations/qpos"][:], f["action"][:]
        ee = f["observations/ee_pose"][:]
        depth = f["observations/images/top_depth"][:]
    arms = np.r_[0:6, 7:13]
    # joint targets are the arm state reached at the next frame; obs[t] is the state before action[t]
    np.testing.assert_array_equal(action[:-1, arms], qpos[1:, arms])
    np.testing.assert_allclose(qpos[0, :6], [0, -0.96, 1.16, 0, -0.3, 0], atol=0.01)  # START_ARM_POSE
    # grippers: normalised 0 (closed) .. 1 (open); the scripted hand-over opens and closes both
    assert set(np.unique(action[:, [6, 13]].round(6))) >= {0.0, 1.0}
    assert action[:, [6, 13]].min() >= 0.0 and action[:, [6, 13]].max() <= 1.0
    np.testing.assert_allclose(np.linalg.norm(ee[..., 3:], axis=-1), 1.0, atol=1e-5)
    assert ee[0, 0, 0] < 0 < ee[0, 1, 0]  # arm 0 is the left arm (negative x at the start)
    assert 0.7 < np.median(depth[depth > 0]) < 0.81  # mostly the table, 0.8 m below the camera


def test_calibration_and_instructions(recorded):
    out, _, _ = recorded
    cal = AlohaCalibration.load(out / "calibration.json")
    cam = cal.camera("top")
    assert (cam.width, cam.height, cam.depth_scale) == (W, H, 1.0)
    assert cal.world_frame == "mujoco_world"
    instructions = json.loads((out / "instructions.json").read_text())
    assert instructions == {"episode_0.hdf5": TASKS["transfer-cube"].instruction}
    assert not list(out.glob("*.tmp"))


def test_failures_left_out_unless_kept(tmp_path, monkeypatch, gl_ok):
    class HoldStill:
        episode_steps = 100

        def __init__(self, env):
            self.target = env.mocap_target()

        def act(self, t):
            return self.target

    monkeypatch.setattr(recorder, "scripted_policy", HoldStill)
    dropped = recorder.record(tmp_path / "a", episodes=2, height=H, width=W)
    assert dropped.success_rate == 0.0 and dropped.written == []
    assert dropped.stages == {0: 2, 1: 0, 2: 0, 3: 0, 4: 0}
    assert json.loads((tmp_path / "a" / "instructions.json").read_text()) == {}
    kept = recorder.record(tmp_path / "b", episodes=2, height=H, width=W, fps=10, keep_failures=True)
    assert [p.name for p in kept.written] == ["episode_0.hdf5", "episode_1.hdf5"]
    with h5py.File(kept.written[1], "r") as f:
        assert f["action"].shape == (20, 14)  # 100 control steps at 10 fps = every 5th step
        assert int(f.attrs["reward"]) == 0 and not bool(f.attrs["success"]) and int(f.attrs["seed"]) == 1


def test_bad_arguments(tmp_path, recorded):
    with pytest.raises(ConfigError, match="must divide the 50 Hz"):
        recorder.record(tmp_path / "x", fps=7)
    with pytest.raises(ConfigError, match="already holds episode"):
        recorder.record(recorded[0], episodes=1)
    assert [recorder.frame_stride(f) for f in (50, 25, 10)] == [1, 2, 5]
    with pytest.raises(ConfigError, match="moves with an arm"):
        recorder.record(tmp_path / "wrist", camera="left_wrist", height=H, width=W)
    assert not (tmp_path / "wrist").exists()  # nothing half-written


def test_cli_records_and_reports_success(tmp_path, gl_ok):
    from typer.testing import CliRunner

    from geomola.cli.record import app

    res = CliRunner().invoke(
        app, ["aloha-sim", str(tmp_path / "o"), "--episodes", "1", "--size", "24x32", "--seed", "2"]
    )
    assert res.exit_code == 0, res.output
    assert "scripted success 1/1 = 100%" in res.output
    assert (tmp_path / "o" / "episode_0.hdf5").exists()
    bad = CliRunner().invoke(app, ["aloha-sim", str(tmp_path / "p"), "--fps", "7"])
    assert bad.exit_code == 1 and "must divide" in bad.output
