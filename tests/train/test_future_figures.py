"""Predicted futures as pictures: the panels hold exactly the past, predicted and true frames; PNG sizes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geomola.data.dataset import open_dataset
from geomola.data.preview import height_image
from geomola.train import future_figures as ff
from tests.fixtures.synthetic import write_synthetic_dataset
from tests.fixtures.tiny_models import tiny_latent_model

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("futures") / "ds"
    return open_dataset(write_synthetic_dataset(root, n_episodes=2, length=8, size=(16, 16)))


def test_pick_windows():
    assert ff.pick_windows(3, 4) == [0, 1, 2]
    assert ff.pick_windows(10, 4) == [0, 3, 6, 9]


def test_height_image_known_colours():
    pm = np.array([[[0, 0, 0.0], [0, 0, 1.0]], [[0, 0, np.nan], [0, 0, 0.5]]])
    img = height_image(pm, 0.0, 1.0)
    from matplotlib import colormaps

    np.testing.assert_allclose(img[0, 0], colormaps["viridis"](0.0)[:3])
    np.testing.assert_allclose(img[0, 1], colormaps["viridis"](1.0)[:3])
    np.testing.assert_allclose(img[1, 0], [0.5, 0.5, 0.5])  # invalid: grey


def test_panels_hold_past_predicted_and_true_frames(ds, tmp_path):
    from geomola.data.windows import FrameWindowDataset

    model = tiny_latent_model(ds)
    windows = FrameWindowDataset(ds, [0, 1], window=2, cameras=["front"], image_size=(16, 16))
    frames = ff.window_panels(model, windows[3], steps=2, seed=0)
    assert set(frames) == {f"{k}_{g}" for k in ("rgb", "pointmap") for g in ff.GROUPS}
    assert frames["rgb_predicted"].shape == frames["rgb_true"].shape == (1, 2, 16, 16, 3)
    sample = windows[3]  # the true future RGB is the stored frames, back from [-1, 1]
    true_rgb = (sample["rgb_future"][:, 0].permute(0, 2, 3, 1).numpy() + 1) / 2  # (w, camera, 3, H, W)
    np.testing.assert_allclose(frames["rgb_true"][0], true_rgb, atol=1e-6)

    fig = ff.future_figure(frames, ["front"], (0.0, 0.3), "t")
    images = [ax.get_images()[0].get_array() for ax in fig.axes if ax.get_images()]
    assert len(images) == 2 * 3 * 2  # rows rgb + height, columns 2 past + 2 predicted + 2 true
    np.testing.assert_allclose(images[5], np.clip(frames["rgb_true"][0, 1], 0, 1), atol=1e-6)  # row 0, last column
    np.testing.assert_allclose(images[6 + 2], height_image(frames["pointmap_predicted"][0, 0], 0.0, 0.3), atol=1e-6)

    from PIL import Image

    paths = ff.write_future_figures(model, windows, tmp_path / "futures", k=2, steps=2)
    assert [p.name for p in paths] == ["val_episode0_t0.png", "val_episode1_t7.png"]
    png = np.asarray(Image.open(paths[0]).convert("RGB"))
    assert png.shape[:2] == (round((1.8 * 2 + 0.7) * 100), round((1.7 * 6 + 0.4) * 100))
    assert png.std() > 10
