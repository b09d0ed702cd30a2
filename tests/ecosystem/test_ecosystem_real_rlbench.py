"""The real RLBench sample through LeRobot and 3D Diffuser Actor's formats and back."""

from __future__ import annotations

import numpy as np
import pytest

import geomola
from geomola.data.dda_export import export_3dda, keyframes
from geomola.pipelines.dda import DDASource
from geomola.pipelines.driver import ConvertOptions, convert

OPTS = ConvertOptions(show_progress=False)


def test_real_sample_through_3dda(rlbench_converted, tmp_path):
    export_3dda(rlbench_converted, tmp_path / "dd")
    convert(DDASource(), tmp_path / "dd", tmp_path / "back", OPTS)
    a, b = geomola.open_dataset(rlbench_converted), geomola.open_dataset(tmp_path / "back")
    by_variation = {e.variation: i for i, e in enumerate(b.episodes)}  # back in variation order
    for i in range(len(a)):
        ea = a.episode(i)
        eb = b.episode(by_variation[ea.record.variation])
        obs = keyframes(ea)[:-1]
        np.testing.assert_array_equal(eb.rgb("front"), ea.rgb("front", obs))
        np.testing.assert_array_equal(eb.pointmap("front"), ea.pointmap("front", obs))
        # RLBench's front camera at 128 px: fx = fy = 175.8386, cx = cy = 64 (FORMATS.md), recovered from the points
        np.testing.assert_allclose(eb.intrinsics("front"), ea.intrinsics("front", obs), atol=0.2)
        np.testing.assert_allclose(eb.extrinsics("front"), ea.extrinsics("front", obs), atol=2e-3)


def test_real_sample_through_lerobot(rlbench_converted, tmp_path):
    pytest.importorskip("pyarrow", reason="pyarrow is not installed (pip install 'geomola[ecosystem]')")
    from geomola.data.lerobot_export import export_lerobot
    from geomola.pipelines.lerobot import LeRobotSource

    export_lerobot(rlbench_converted, tmp_path / "lr")
    convert(LeRobotSource(), tmp_path / "lr", tmp_path / "back", OPTS)
    a, b = geomola.open_dataset(rlbench_converted), geomola.open_dataset(tmp_path / "back")
    names = [
        "ee_pose",
        "gripper",
        "gripper_raw",
        "joints",
        *(f"extras/{k}" for k in a.manifest.extras),
        *(f"front/{f}" for f in ("rgb", "pointmap", "intrinsics", "extrinsics")),
    ]
    assert b.manifest.extras == a.manifest.extras
    for i in range(len(a)):
        for name in names:
            np.testing.assert_array_equal(b.episode(i).get(name), a.episode(i).get(name), err_msg=name)
        assert b.episodes[i].keyposes == a.episodes[i].keyposes and b.episodes[i].variation == a.episodes[i].variation
