"""geomola.open_dataset: episodes, arrays by name, frame selections, and validation."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import geomola
from geomola.data.validate import validate_dataset
from geomola.errors import InputError


def test_episode_arrays_by_name(synthetic_dataset):
    ds = geomola.open_dataset(synthetic_dataset)
    assert len(ds) == 3 and ds.num_frames == 36 and ds.camera_names == ["front"]
    ep = ds.episode(1)
    assert ep.length == 12 and ep.task == "lift_box" and ep.instructions[0].startswith("lift box")
    assert ep["front/rgb"].shape == (12, 32, 32, 3) and ep["front/rgb"].dtype == np.uint8
    assert ep.pointmap("front").dtype == np.float32
    state = ep["ee_state"]
    np.testing.assert_array_equal(state[..., :7], ep["ee_pose"])
    np.testing.assert_array_equal(state[..., 7], ep["gripper"])
    np.testing.assert_array_equal(ep.rgb("front", [5, 2, 5]), ep.rgb("front")[[5, 2, 5]])
    np.testing.assert_array_equal(ep.get("joints", slice(3, 9, 2)), ep["joints"][3:9:2])
    with pytest.raises(IndexError):
        ep.rgb("front", 12)
    with pytest.raises(KeyError):
        ep["nonsense"]
    frames = ds.read_frames(2, [0, 11], ["front/pointmap", "ee_pose"])
    assert frames["front/pointmap"].shape == (2, 32, 32, 3)


def test_validate_accepts_a_sound_dataset(synthetic_dataset):
    assert validate_dataset(synthetic_dataset) == []


def test_validate_lists_each_problem(tmp_path, synthetic_dataset):
    broken = tmp_path / "broken"
    shutil.copytree(synthetic_dataset, broken)
    manifest = json.loads((broken / "manifest.json").read_text())
    manifest["num_frames"] += 1
    (broken / "manifest.json").write_text(json.dumps(manifest))
    import zarr

    g = zarr.open_group(str(broken / "shards" / "shard-00000.zarr"), mode="a")
    ext = g["cameras/front/extrinsics"]
    bad = ext[:]
    bad[3, :3, :3] *= 2.0  # not a rigid transform any more
    ext[:] = bad
    meta = dict(g.attrs["geomola"])
    meta["episodes"][1]["keyposes"] = [5, 3]
    g.attrs["geomola"] = meta
    problems = [str(p) for p in validate_dataset(broken)]
    assert any("not rigid" in p for p in problems)
    assert any("num_frames is 37" in p for p in problems)
    assert any("not strictly increasing" in p for p in problems)


def test_open_errors_name_the_file(tmp_path):
    with pytest.raises(InputError, match="manifest.json is missing"):
        geomola.open_dataset(tmp_path)
    (tmp_path / "manifest.json").write_text("{broken")
    with pytest.raises(InputError, match="is not valid JSON"):
        geomola.open_dataset(tmp_path)
