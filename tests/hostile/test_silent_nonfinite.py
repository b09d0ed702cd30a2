"""Silent wrong results: NaN or Inf in source poses and joints (issue 13, item 7).

They were accepted: the manifest got NaN/Infinity statistics (not valid JSON) and NaN workspace
bounds. Now the episode is refused with the file and frame named, or skipped with --on-error skip;
the manifest never holds a non-finite number.
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from tests.fixtures.aloha_writer import write_aloha_dataset
from tests.fixtures.calvin_writer import frame_file, write_calvin_split
from tests.hostile.conftest import one_line_error, run_cli


def strict_json(path):
    """Parse JSON refusing NaN and Infinity (as every strict JSON reader does)."""

    def refuse(token):
        raise ValueError(f"{path} holds {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


def _aloha(raw, out, capsys, *extra):
    return run_cli(["convert", "aloha", raw, out, "-q", *extra], capsys)


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_non_finite_joint_is_refused_naming_file_and_frame(tmp_path, capsys, value):
    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=2, T=6, size=(8, 8))
    with h5py.File(raw / "episode_1.hdf5", "r+") as f:
        f["/observations/qpos"][4, 2] = value
    line = one_line_error(*_aloha(raw, tmp_path / "out", capsys))
    assert "episode_1.hdf5" in line and "frame 4" in line and "NaN or Inf" in line
    assert not (tmp_path / "out").exists()


def test_non_finite_stored_pose_is_refused(tmp_path, capsys):
    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=1, T=6, size=(8, 8), ee_pose=True)
    with h5py.File(raw / "episode_0.hdf5", "r+") as f:
        f["/observations/ee_pose"][2, 0, 1] = np.inf
    line = one_line_error(*_aloha(raw, tmp_path / "out", capsys))
    assert "frame 2" in line and "ee_pose" in line


def test_non_finite_joint_is_skipped_and_the_manifest_is_strict_json(tmp_path, capsys):
    raw = write_aloha_dataset(tmp_path / "raw", n_episodes=3, T=6, size=(8, 8))
    with h5py.File(raw / "episode_1.hdf5", "r+") as f:
        f["/observations/qpos"][0, 0] = np.nan
    code, err = _aloha(raw, tmp_path / "out", capsys, "--on-error", "skip")
    assert code == 0, err
    manifest = strict_json(tmp_path / "out" / "manifest.json")
    assert manifest["num_episodes"] == 2
    assert [s["path"].endswith("episode_1.hdf5") for s in manifest["skipped"]] == [True]
    assert "frame 0" in manifest["skipped"][0]["reason"]


def test_non_finite_calvin_robot_state_names_the_frame_file(tmp_path, capsys):
    split = write_calvin_split(
        tmp_path / "training",
        n_episodes=2,
        episode_len=6,
        lang=False,
        static_size=16,
        gripper_size=8,
        tactile_size=(4, 4),
    )
    bad = frame_file(split.path, split.episodes[0][0] + 3)
    with np.load(bad) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["robot_obs"][1] = np.nan
    np.savez_compressed(bad, **arrays)
    line = one_line_error(
        *run_cli(["convert", "calvin", split.path, tmp_path / "out", "--segments", "play", "-q"], capsys)
    )
    assert "frame 3" in line and bad.name in line
