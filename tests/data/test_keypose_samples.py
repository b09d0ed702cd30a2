"""Keypose samples over a synthetic converted dataset: pairs, history, targets, views, augmentation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

import geomola
from geomola.data.keypose_samples import KeyposeSampleDataset, keypose_pairs, rescale_crop
from geomola.errors import ConfigError


def test_keypose_pairs_start_frame_then_each_keypose():
    assert keypose_pairs([3, 7, 11], 12) == [(0, 3), (3, 7), (7, 11)]
    assert keypose_pairs([0, 5], 6) == [(0, 5)]  # a keypose at frame 0 is not a target
    assert keypose_pairs([], 6) == []


def test_dense_pairs_observe_every_nth_frame_of_each_segment():
    assert keypose_pairs([3, 7, 11], 12, dense_stride=2) == [(0, 3), (2, 3), (3, 7), (5, 7), (7, 11), (9, 11)]
    assert keypose_pairs([3, 7, 11], 12, dense_stride=0) == keypose_pairs([3, 7, 11], 12)
    with pytest.raises(ConfigError, match="dense_stride"):
        keypose_pairs([3], 5, dense_stride=-1)


@pytest.fixture(scope="module")
def ds(synthetic_dataset):
    return geomola.open_dataset(synthetic_dataset)


@pytest.mark.parametrize("dense_stride", [0, 2])
def test_keypose_mode_targets_are_the_next_keypose(ds, dense_stride):
    data = KeyposeSampleDataset(ds, mode="keypose", history=3, dense_stride=dense_stride)
    n_expected = sum(len(keypose_pairs(r.keyposes, r.length, dense_stride)) for r in ds.episodes)
    assert len(data) == n_expected > 0
    if dense_stride:
        assert n_expected > sum(len(keypose_pairs(r.keyposes, r.length)) for r in ds.episodes)
    for i in range(len(data)):
        s = data[i]
        states = ds.episode(s["episode"])["ee_state"]
        np.testing.assert_allclose(s["ee_state"].numpy(), states[s["frame"]])
        np.testing.assert_allclose(s["target_position"][0].numpy(), states[s["target_frame"], :, :3])
        np.testing.assert_allclose(s["target_rotation"][0].numpy(), states[s["target_frame"], :, 3:7])
        np.testing.assert_allclose(s["target_gripper"][0].numpy(), states[s["target_frame"], :, 7])
        keys = [k for k in ds.episodes[s["episode"]].keyposes if k < s["frame"]][-3:]
        assert int(s["history_valid"].sum()) == len(keys)
        if keys:  # most recent keypose last, padding first
            np.testing.assert_allclose(s["history"][-len(keys) :].numpy(), states[keys])
        assert s["instruction"] == ds.episodes[s["episode"]].instructions[0]
        assert s["keypose_index"] == sorted(ds.episodes[s["episode"]].keyposes).index(s["target_frame"])


def test_views_are_unit_rgb_metric_pointmaps_and_masks(ds):
    s = KeyposeSampleDataset(ds)[0]
    ep = ds.episode(s["episode"])
    assert s["rgb"].shape == (1, 3, 32, 32) and s["rgb"].dtype == torch.float32
    assert 0.0 <= float(s["rgb"].min()) and float(s["rgb"].max()) <= 1.0
    pm = ep.pointmap("front", s["frame"])
    valid = np.isfinite(pm).all(-1)
    np.testing.assert_array_equal(s["valid"][0].numpy(), valid)
    np.testing.assert_allclose(s["pointmap"][0].permute(1, 2, 0).numpy()[valid], pm[valid])
    assert float(s["pointmap"][0][:, ~torch.from_numpy(valid)].abs().sum()) == 0.0  # NaN -> 0


def test_trajectory_mode_path_hits_both_ends(ds):
    data = KeyposeSampleDataset(ds, mode="trajectory", horizon=7)
    s = data[1]
    states = ds.episode(s["episode"])["ee_state"]
    assert s["target_position"].shape == (7, 1, 3) and s["target_rotation"].shape == (7, 1, 4)
    np.testing.assert_allclose(s["target_position"][0].numpy(), states[s["frame"], :, :3], atol=1e-6)
    np.testing.assert_allclose(s["target_position"][-1].numpy(), states[s["target_frame"], :, :3], atol=1e-6)
    assert float(s["target_gripper"][-1, 0]) == states[s["target_frame"], 0, 7]


def test_resize_and_batches_collate(ds):
    data = KeyposeSampleDataset(ds, image_size=16, augment=True)
    batch = next(iter(DataLoader(data, batch_size=3)))
    assert batch["rgb"].shape == (3, 1, 3, 16, 16) and batch["valid"].shape == (3, 1, 16, 16)
    assert len(batch["instruction"]) == 3 and batch["history"].shape == (3, 3, 1, 8)
    norm = data.normalizer(0.05)
    lo = np.asarray(ds.statistics.workspace_bounds.lo) - 0.05
    np.testing.assert_allclose(norm.lo, lo)


def test_augmentation_crops_rgb_and_pointmap_together():
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:16, 0:16]
    rgb = np.stack([xx * 10, yy * 10, np.zeros_like(xx)], -1).astype(np.uint8)
    pm = np.stack([xx, yy, np.ones_like(xx)], -1).astype(np.float32)  # the pointmap "is" the pixel grid
    for scale in (0.75, 1.0, 1.25):
        r, p = rescale_crop(rgb, pm, scale, rng)
        assert r.shape == rgb.shape and p.shape == pm.shape
        ok = np.isfinite(p).all(-1)
        assert ok.any()
        # wherever a point survived, the colour is the one of the same source pixel (same crop)
        src_x, src_y = p[ok, 0].astype(int), p[ok, 1].astype(int)
        assert np.abs(r[ok, 0].astype(int) - rgb[src_y, src_x, 0].astype(int)).max() <= 10
        assert np.abs(r[ok, 1].astype(int) - rgb[src_y, src_x, 1].astype(int)).max() <= 10
        if scale < 1:
            assert (~ok).any()  # padding has no depth


def test_augmentation_is_seeded_per_epoch(ds):
    data = KeyposeSampleDataset(ds, augment=True, seed=3)
    first = [data[i]["pointmap"] for i in range(3)]
    for i in range(3):
        torch.testing.assert_close(first[i], data[i]["pointmap"])  # same seed, epoch, index: same draw
    data.set_epoch(1)
    assert any(not torch.equal(first[i], data[i]["pointmap"]) for i in range(3))
    data.set_epoch(0)
    torch.testing.assert_close(first[0], data[0]["pointmap"])


class _CountingEpisode:
    """An episode proxy that counts the frames it decodes."""

    def __init__(self, ep, counter: list[int]):
        self._ep, self._counter = ep, counter

    def __getattr__(self, name):
        return getattr(self._ep, name)

    def __getitem__(self, key):
        return self._ep[key]

    def rgb(self, cam, frame):
        self._counter[0] += 1
        return self._ep.rgb(cam, frame)


def test_view_cache_decodes_each_view_once_and_serves_the_same_samples(ds, monkeypatch):
    plain = KeyposeSampleDataset(ds, image_size=16, augment=True, seed=5)
    cached = KeyposeSampleDataset(ds, image_size=16, augment=True, seed=5, cache_bytes=2**30)
    decodes = [0]
    original = ds.episode
    monkeypatch.setattr(ds, "episode", lambda e: _CountingEpisode(original(e), decodes))
    for _ in range(3):  # three epochs: the same augmented draws, decoded only in the first
        for i in range(len(cached)):
            a, b = plain[i], cached[i]
            torch.testing.assert_close(a["rgb"], b["rgb"])
            torch.testing.assert_close(a["pointmap"], b["pointmap"])
    views = len({(s.episode, s.frame) for s in cached.samples})
    assert decodes[0] == 3 * len(plain) + views  # the plain set decodes every draw, the cached one once per view
    assert len(cached._views_cache) == views


def test_view_cache_stops_adding_at_its_budget():
    from geomola.data.view_cache import ViewCache

    one = (np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4, 3), np.float32))  # 48 + 192 bytes
    cache = ViewCache(max_bytes=500)
    loads = []
    for key in range(4):
        cache.get(key, lambda: (loads.append(1), (one[0].copy(), one[1].copy()))[1])
    assert len(cache) == 2 and cache.bytes == 480  # a third view would pass 500 bytes
    cache.get(0, lambda: pytest.fail("a kept view is not loaded again"))
    assert not cache.get(0, lambda: one)[1].flags.writeable  # callers cannot alter what is kept
    with pytest.raises(ValueError, match=">= 0"):
        ViewCache(-1)
