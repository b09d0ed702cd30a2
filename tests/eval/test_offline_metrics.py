"""Offline policy metrics with hand-computed answers: cm, geodesic degrees, gripper accuracy, 1 cm & 5 deg."""

from __future__ import annotations

import math

import pytest
import torch

from geomola.eval.offline import pose_errors, summarize


def _zquat(deg: float) -> list[float]:
    a = math.radians(deg) / 2
    return [0.0, 0.0, math.sin(a), math.cos(a)]


def test_pose_errors_known_values():
    batch = {
        "target_position": torch.tensor([[[[0.0, 0.0, 0.0]]], [[[1.0, 1.0, 1.0]]]]),  # (B=2, h=1, A=1, 3)
        "target_rotation": torch.tensor([[[_zquat(0.0)]], [[_zquat(30.0)]]]),
        "target_gripper": torch.tensor([[[1.0]], [[0.0]]]),
    }
    pred = {
        "position": torch.tensor([[[[0.03, 0.04, 0.0]]], [[[1.0, 1.0, 1.005]]]]),  # 5 cm and 0.5 cm off
        "rotation": torch.tensor([[[_zquat(10.0)]], [[[-v for v in _zquat(33.0)]]]]),  # 10 deg; -q of 33 deg: 3 deg
        "gripper": torch.tensor([[[0.9]], [[0.7]]]),
    }
    err = pose_errors(pred, batch)
    torch.testing.assert_close(err["position_cm"][:, 0], torch.tensor([5.0, 0.5]), atol=1e-4, rtol=0)
    torch.testing.assert_close(err["rotation_deg"][:, 0], torch.tensor([10.0, 3.0]), atol=1e-3, rtol=0)
    assert err["gripper_ok"][:, 0].tolist() == [True, False]
    rows = [{k: float(v[i, 0]) for k, v in err.items()} for i in range(2)]
    m = summarize(rows)
    assert m.n == 2 and m.position_error_cm == pytest.approx(2.75, abs=1e-4)
    assert m.rotation_error_deg == pytest.approx(6.5, abs=1e-3)
    assert m.gripper_accuracy == 0.5 and m.within_1cm_5deg == 0.5  # only the second is within 1 cm and 5 deg


def test_trajectory_error_averages_the_horizon():
    batch = {
        "target_position": torch.zeros(1, 4, 1, 3),
        "target_rotation": torch.tensor(_zquat(0.0)).expand(1, 4, 1, 4),
        "target_gripper": torch.ones(1, 4, 1),
    }
    pos = torch.zeros(1, 4, 1, 3)
    pos[0, :, 0, 0] = torch.tensor([0.0, 0.02, 0.04, 0.0])  # last step exact, 1.5 cm on average
    err = pose_errors({"position": pos, "rotation": batch["target_rotation"], "gripper": torch.ones(1, 4, 1)}, batch)
    assert float(err["position_cm"][0, 0]) == pytest.approx(0.0, abs=1e-6)
    assert float(err["trajectory_cm"][0, 0]) == pytest.approx(1.5, abs=1e-5)


def test_summary_of_nothing_is_nan():
    m = summarize([])
    assert m.n == 0 and math.isnan(m.position_error_cm)


def test_summary_p90_and_keypose_groups():
    rows = [
        {"position_cm": float(v), "rotation_deg": 0.0, "gripper_ok": True, "trajectory_cm": float(v)} for v in range(11)
    ]
    m = summarize(rows)  # 0..10 cm: median 5, 90th percentile 9
    assert m.position_error_cm_median == pytest.approx(5.0) and m.position_error_cm_p90 == pytest.approx(9.0)
