"""The `tiny` pretraining preset on the real RLBench sample: it must learn, not only run (slow).

The pointmap VAE trains 600 steps instead of the preset's 1500, on one thread: the overfit bars hold with
wide margins there (measured with the low-pass grid: VAE 2.0 mm, futures 0.70x copy-last and 0.64x
copy-last through the VAE; benchmarks/RESULTS.md), and the test takes half the time of the full preset.
"""

from __future__ import annotations

import pytest
import torch

from geomola.runs.config import load_config
from geomola.train.pretrain import run_pretrain


@pytest.fixture
def one_thread():
    """One thread, as the figures above were measured (the thread count changes the rounding)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.slow(minutes=6)
@pytest.mark.timeout(1800)
def test_tiny_preset_beats_copy_last_frame_on_the_real_rlbench_sample(rlbench_converted, tmp_path, one_thread):
    """Overfitting check: VAE under 10 mm, future pointmaps better than copying the last frame."""
    cfg = load_config("pretrain/tiny", None, {"vae_train.steps": 600})
    report = run_pretrain(cfg, rlbench_converted, tmp_path / "run", log=lambda m: None)

    vae = report["vae"]["pointmap"]["train"]
    assert vae["median_mm"] < 10.0, vae

    future = report["latents"]["train"]  # the training windows of the two training episodes
    assert future["pm_l1_mm"] < future["copy_last_pm_l1_mm"], future
    # the prediction is better than the VAE's own rendering of "nothing moves" by a clear margin
    assert future["pm_l1_mm"] < 0.8 * future["copy_last_vae_pm_l1_mm"], future

    codebook = report["latents"]["codebook"]
    assert codebook["run_utilisation"] * cfg.latent_config().codebook.num_codes > 1, codebook
