"""The `tiny` pretraining preset on the real RLBench sample: it must learn, not only run (slow)."""

from __future__ import annotations

import pytest
import torch

from geomola.runs.config import load_config
from geomola.train.pretrain import run_pretrain


@pytest.fixture
def two_threads():
    """Both cores for the one long test (other test modules pin torch to one thread)."""
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@pytest.mark.slow(minutes=12)
@pytest.mark.timeout(1800)
def test_tiny_preset_beats_copy_last_frame_on_the_real_rlbench_sample(rlbench_converted, tmp_path, two_threads):
    """Overfitting check: VAE under 10 mm, future pointmaps better than copying the last frame."""
    cfg = load_config("pretrain/tiny", None, {})
    report = run_pretrain(cfg, rlbench_converted, tmp_path / "run", log=lambda m: None)

    vae = report["vae"]["pointmap"]["train"]
    assert vae["median_mm"] < 10.0, vae

    future = report["latents"]["train"]  # the training windows of the two training episodes
    assert future["pm_l1_mm"] < future["copy_last_pm_l1_mm"], future
    # the prediction is better than the VAE's own rendering of "nothing moves" by a clear margin
    assert future["pm_l1_mm"] < 0.8 * future["copy_last_vae_pm_l1_mm"], future

    codebook = report["latents"]["codebook"]
    assert codebook["run_utilisation"] * cfg.latent_config().codebook.num_codes > 1, codebook
