"""FrameWindowDataset on the synthetic fixture: shapes, ranges, edge padding, past/future known answers."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

import geomola
from geomola.data.windows import (
    CURRENT_ONLY,
    FrameWindowDataset,
    collate_windows,
    denormalize_points,
    encoder_rgb,
    keypose_future,
    next_keypose,
    normalize_points,
    window_frames,
)
from geomola.errors import ConfigError

if str(Path(__file__).resolve().parents[2]) not in sys.path:  # until pytest's pythonpath includes the repo root
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from tests.fixtures.synthetic import write_synthetic_dataset  # noqa: E402


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("win") / "ds"
    return geomola.open_dataset(
        write_synthetic_dataset(root, n_episodes=3, length=10, cameras=("front", "wrist"), size=(16, 20))
    )


def test_window_frames_known_answer():
    past, future, rp, rf = window_frames(1, 10, 3, stride=1)
    assert past.tolist() == [0, 0, 1] and rp.tolist() == [False, True, True]
    assert future.tolist() == [2, 3, 4] and rf.all()
    past, future, rp, rf = window_frames(8, 10, 3, stride=2)
    assert past.tolist() == [4, 6, 8] and future.tolist() == [9, 9, 9]
    assert rf.tolist() == [False, False, False] and rp.all()


def test_keypose_future_known_answers():
    keys = [3, 9, 15]  # 15 lies outside a 12-frame episode and is ignored
    assert [next_keypose(t, 12, keys) for t in (0, 2, 3, 8, 9, 10, 11)] == [3, 3, 9, 9, 11, 11, 11]
    cases = {  # t: (future, real) with w = 3 in a 12-frame episode
        0: ([1, 2, 3], [True] * 3),  # gap 3: one frame apart, ending on the keypose
        3: ([5, 7, 9], [True] * 3),  # at a keypose: spread up to the next one
        4: ([6, 8, 9], [True] * 3),  # gap 5: ceil(5/3, 10/3, 15/3) = 2, 4, 5
        8: ([9, 9, 9], [True] * 3),  # gap 1 < w: the keypose repeated, a real frame
        9: ([10, 11, 11], [True] * 3),  # at the last keypose: up to the episode's last frame
        11: ([11, 11, 11], [False] * 3),  # the last frame has no future
    }
    for t, (future, real) in cases.items():
        got, mask = keypose_future(t, 12, 3, keys)
        assert got.tolist() == future and mask.tolist() == real, t
    assert keypose_future(0, 12, 3, [])[0].tolist() == [4, 8, 11]  # no keyposes: spread to the last frame
    assert keypose_future(2, 12, 1, keys)[0].tolist() == [3]


def test_window_frames_keypose_future_keeps_the_strided_past():
    past, future, rp, rf = window_frames(3, 12, 3, stride=2, future="keypose", keyposes=[3, 9])
    assert past.tolist() == [0, 1, 3] and rp.tolist() == [False, True, True]
    assert future.tolist() == [5, 7, 9] and rf.all()
    same = window_frames(3, 12, 3, stride=2, future="stride", keyposes=[3, 9])
    assert same[1].tolist() == [5, 7, 9] and window_frames(3, 12, 3, stride=2)[1].tolist() == [5, 7, 9]
    assert window_frames(5, 12, 2, stride=1, future="keypose", keyposes=[9])[1].tolist() == [7, 9]
    with pytest.raises(ConfigError, match="future"):
        window_frames(3, 12, 3, future="keyframe")


def test_dataset_serves_the_keypose_frames(ds):
    assert list(ds.episodes[1].keyposes) == [3, 8, 9]  # the fixture's keyposes at length 10
    wd = FrameWindowDataset(ds, [1], window=3, cameras="front", stride=2, future="keypose")
    states = np.asarray(ds.episode(1)["ee_state"], np.float32)
    rgb = encoder_rgb(np.stack([ds.episode(1).rgb("front", f) for f in range(10)]), (16, 20))
    for t, past, future, real in ((4, [0, 2, 4], [6, 7, 8], [True] * 3), (9, [5, 7, 9], [9, 9, 9], [False] * 3)):
        item = wd[t]
        assert item["frame"] == t and item["pad_future"].tolist() == real
        np.testing.assert_array_equal(item["ee_state_past"].numpy(), states[past])
        np.testing.assert_array_equal(item["ee_state_future"].numpy(), states[future])
        np.testing.assert_allclose(item["rgb_future"].numpy(), rgb[future])
    assert wd.frame_indices(1, 8)[1].tolist() == [9, 9, 9]
    with pytest.raises(ConfigError, match="future"):
        FrameWindowDataset(ds, [1], window=3, cameras="front", future="next")


def test_points_normalise_and_back():
    lo, hi = [0.0, -1.0, 2.0], [2.0, 1.0, 4.0]
    p = np.array([[1.0, 0.0, 3.0], [0.0, 1.0, 4.0], [3.0, -2.0, 2.5]], np.float32)
    x = normalize_points(p, lo, hi)
    np.testing.assert_allclose(x, [[0, 0, 0], [-1, 1, 1], [1, -1, -0.5]])
    np.testing.assert_allclose(denormalize_points(x[:2], lo, hi), p[:2], atol=1e-6)
    np.testing.assert_allclose(denormalize_points(torch.tensor(x[:2]), lo, hi).numpy(), p[:2], atol=1e-6)


def test_shapes_and_ranges_single_camera(ds):
    wd = FrameWindowDataset(ds, [0, 2], window=3, cameras="front")
    assert len(wd) == 20 and wd.locate(13) == (2, 3)
    item = wd[5]
    assert item["rgb_past"].shape == (3, 3, 16, 20) and item["rgb_future"].dtype == torch.float32
    assert item["pointmap_future"].shape == (3, 3, 16, 20)
    assert item["valid_past"].shape == (3, 1, 16, 20) and item["valid_past"].dtype == torch.bool
    assert item["ee_state_past"].shape == (3, 1, 8)
    assert item["pad_past"].shape == (3,) and item["lang_embedding"].shape == (0,)
    assert item["episode"] == 0 and item["frame"] == 5 and item["task"] == ds.episodes[0].task
    assert item["instruction"] in ds.episodes[0].instructions
    for key in ("rgb_past", "pointmap_past", "pointmap_future"):
        assert item[key].min() >= -1 and item[key].max() <= 1
    assert item["valid_past"].any()
    assert (item["pointmap_past"] * ~item["valid_past"]).abs().sum() == 0  # invalid pixels are 0
    raw = ds.episode(0).pointmap("front", 5)
    ok = np.isfinite(raw).all(-1)
    expect = normalize_points(raw, ds.statistics.scene_bounds.lo, ds.statistics.scene_bounds.hi)
    got = item["pointmap_past"][-1].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(got[ok], expect[ok], atol=1e-6)
    assert torch.equal(item["valid_past"][-1, 0], torch.from_numpy(ok))
    rgb = ds.episode(0).rgb("front", 5).astype(np.float32) / 127.5 - 1
    np.testing.assert_allclose(item["rgb_past"][-1].permute(1, 2, 0).numpy(), rgb, atol=1e-6)


def test_future_of_t_is_past_of_t_plus_w(ds):
    w = 3
    wd = FrameWindowDataset(ds, None, window=w, cameras=["front", "wrist"])
    a, b = wd[1], wd[1 + w]  # episode 0, frames 1 and 4
    for key in ("rgb", "pointmap", "valid", "ee_state"):
        assert torch.equal(a[f"{key}_future"], b[f"{key}_past"]), key
    assert a["pad_future"].all() and b["pad_past"].all()


def test_current_only_items_repeat_the_current_frame_and_say_so(ds):
    whole = FrameWindowDataset(ds, window=2, cameras=["front", "wrist"], stride=2, rays=True)
    current = FrameWindowDataset(ds, window=2, cameras=["front", "wrist"], stride=2, rays=True, current_only=True)
    a, b = whole[13], current[13]  # episode 1, t = 3
    assert CURRENT_ONLY not in a and b[CURRENT_ONLY] is True
    for key in ("rgb", "pointmap", "valid", "rays", "origin", "range", "ee_state"):
        now = a[f"{key}_past"][-1]
        assert torch.equal(b[f"{key}_past"], now.expand_as(a[f"{key}_past"])), key
        assert torch.equal(b[f"{key}_future"], now.expand_as(a[f"{key}_future"])), key
    for key in ("pad_past", "pad_future", "frame", "episode", "instruction"):
        assert np.array_equal(np.asarray(a[key]), np.asarray(b[key])), key  # where the window is, unchanged
    assert whole.item(13, current_only=True).keys() == b.keys()


def test_edge_padding_masks(ds):
    wd = FrameWindowDataset(ds, [1], window=4, cameras="front")
    start, end = wd[0], wd[len(wd) - 1]
    assert start["pad_past"].tolist() == [False, False, False, True]
    assert start["pad_future"].all()
    assert torch.equal(start["rgb_past"][0], start["rgb_past"][3])  # repeats the first frame
    assert end["pad_future"].tolist() == [False, False, False, False]
    assert torch.equal(end["rgb_future"][0], end["rgb_past"][-1])  # repeats the last frame
    assert wd[len(wd) - 2]["pad_future"].tolist() == [True, False, False, False]


def test_multi_camera_axis_resize_and_collate(ds):
    wd = FrameWindowDataset(ds, [0], window=2, cameras=["front", "wrist"], image_size=8)
    item = wd[3]
    assert item["rgb_past"].shape == (2, 2, 3, 8, 8) and item["valid_future"].shape == (2, 2, 1, 8, 8)
    batch = next(iter(DataLoader(wd, batch_size=4, collate_fn=collate_windows)))
    assert batch["rgb_past"].shape == (4, 2, 2, 3, 8, 8)
    assert isinstance(batch["instruction"], list) and batch["frame"].tolist() == [0, 1, 2, 3]
    pm_only = FrameWindowDataset(ds, [0], window=2, cameras="front", rgb=False)[0]
    assert "rgb_past" not in pm_only and "pointmap_past" in pm_only


def test_bad_arguments_name_the_problem(ds):
    with pytest.raises(ConfigError, match="no camera"):
        FrameWindowDataset(ds, [0], window=2, cameras="top")
    with pytest.raises(ConfigError, match="episode"):
        FrameWindowDataset(ds, [7], window=2)
    with pytest.raises(ConfigError):
        FrameWindowDataset(ds, [0], window=0)


def test_invalid_points_are_zero_and_masked(ds, monkeypatch):
    original = ds.read_frames

    def with_holes(episode, frames, names):
        out = original(episode, frames, names)
        out["front/pointmap"] = out["front/pointmap"].copy()
        out["front/pointmap"][:, 0, 0, 2] = np.nan  # one coordinate missing is enough to be invalid
        return out

    monkeypatch.setattr(ds, "read_frames", with_holes)
    item = FrameWindowDataset(ds, [0], window=2, cameras="front")[4]
    assert not item["valid_past"][:, 0, 0, 0].any() and item["valid_past"][:, 0, 1, 1].all()
    assert torch.equal(item["pointmap_past"][:, :, 0, 0], torch.zeros(2, 3))
    assert torch.isfinite(item["pointmap_future"]).all()


def test_trains_through_the_trainer_with_workers(ds, tmp_path):
    from geomola.runs.config import RunConfig, TrainConfig
    from geomola.train import Trainer, read_metrics

    torch.manual_seed(0)
    head = torch.nn.Conv2d(3, 3, 1)

    def loss_fn(batch, step):
        past = batch["pointmap_past"][:, -1]  # (B, 3, H, W)
        err = (head(past) - batch["pointmap_future"][:, 0]) * batch["valid_future"][:, 0]
        return err.pow(2).mean(), {"n_instr": float(len(batch["instruction"]))}

    cfg = RunConfig(
        kind="wintest",
        optim={"lr": 0.01},
        train=TrainConfig(batch_size=4, steps=4, log_every=2, ckpt_every=4, num_workers=1),
    )
    data = FrameWindowDataset(ds, [0, 1], window=2, cameras="front")
    assert Trainer(head, loss_fn, data, cfg, tmp_path, collate_fn=collate_windows).fit().step == 4
    assert [r["n_instr"] for r in read_metrics(tmp_path)] == [4.0, 4.0]


def test_rays_are_the_kept_pixels_unit_directions_known_answer():
    from geomola.data.windows import encoder_points, encoder_rays
    from geomola.geometry.backproject import RayCache

    K = np.array([[[100.0, 0.0, 2.0], [0.0, 50.0, 1.0], [0.0, 0.0, 1.0]]])
    c2w = np.eye(4)[None].copy()
    c2w[0, :3, 3] = [1.0, 2.0, 3.0]
    c2w[0, :3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # camera x -> world y
    points = np.full((1, 4, 8, 3), np.nan, np.float32)
    points[0, 2, 4] = [1.0, 5.0, 7.0]  # kept as output pixel (1, 2): 5 m from the centre
    kept = encoder_points(points, (2, 4))  # keeps rows 0, 2; columns 0, 2, 4, 6
    rays, origin, ranges = encoder_rays(K, c2w, kept, points.shape[1:3], RayCache())
    assert rays.shape == (1, 3, 2, 4) and origin.shape == (1, 3, 1, 1) and ranges.shape == (1, 1, 2, 4)
    assert np.allclose(origin[0, :, 0, 0], [1.0, 2.0, 3.0])
    assert ranges[0, 0, 1, 2] == pytest.approx(5.0) and np.count_nonzero(ranges) == 1  # 0 where invalid
    cam = np.array([(4 - 2) / 100.0, (2 - 1) / 50.0, 1.0])  # pixel (u=4, v=2): column 2, row 1 of the output
    world = np.array([-cam[1], cam[0], cam[2]])
    assert np.allclose(rays[0, :, 1, 2], world / np.linalg.norm(world), atol=1e-6)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-6)


def test_rays_point_at_the_stored_points_of_the_real_rlbench_sample(rlbench_converted):
    from geomola.data.windows import _resize

    ds = geomola.open_dataset(rlbench_converted)
    windows = FrameWindowDataset(ds, [0], window=1, cameras="front", image_size=64, rays=True)
    item = windows[10]
    points = _resize(ds.episode(0).pointmap("front", [10]), (64, 64), nearest=True)[0]  # unclipped metres
    rays, origin = item["rays_past"][0].numpy().transpose(1, 2, 0), item["origin_past"][0, :, 0, 0].numpy()
    valid = np.isfinite(points).all(-1)
    d = points[valid] - origin
    cos = (d * rays[valid]).sum(-1) / np.linalg.norm(d, axis=-1)
    angle = np.arccos(np.clip(cos, -1.0, 1.0))
    assert valid.mean() > 0.5
    assert np.median(angle) < 1e-4 and angle.max() < 2e-3  # float16 storage
    assert np.allclose(item["range_past"][0, 0].numpy()[valid], np.linalg.norm(d, axis=-1), atol=1e-4)
