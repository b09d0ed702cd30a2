"""The `tiny` pretraining preset on freshly recorded ALOHA sim demos (issue 19, item 5; slow).

The demos' seeds are none that any setting was chosen on (the ablation's 0-249, the checks' 910000 and
920000 series): ten scripted transfer-cube demos at 64x64, one held out. The run must show items 2 and 3
of the issue there: a pointmap VAE under 10 mm on the held-out demo, future pointmaps better than copying
the last frame over all pixels of the training windows, and better on the moving pixels of the held-out
windows than copying the last frame, raw and through the VAE.
"""

from __future__ import annotations

import pytest
import torch

pytestmark = [pytest.mark.sim, pytest.mark.slow(minutes=12), pytest.mark.timeout(2400)]

FRESH_SEED = 930_000
DEMOS = 10


def test_tiny_preset_carries_motion_on_fresh_aloha_demos(tmp_path, gl_ok):
    from geomola.pipelines.aloha import AlohaSource
    from geomola.pipelines.driver import ConvertOptions, convert
    from geomola.runs.config import load_config
    from geomola.sim.recorder import record
    from geomola.train.pretrain import run_pretrain

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # beside the other long test, one core each
    try:
        raw = tmp_path / "raw"
        summary = record(raw, task="transfer-cube", episodes=DEMOS, seed=FRESH_SEED, height=64, width=64, fps=25)
        assert sum(r.path is not None for r in summary.results) >= DEMOS - 2, summary  # failed attempts are left out
        convert(AlohaSource(), raw, tmp_path / "data", ConvertOptions(show_progress=False))
        report = run_pretrain(load_config("pretrain/tiny"), tmp_path / "data", tmp_path / "run", log=lambda m: None)
    finally:
        torch.set_num_threads(threads)

    vae = report["vae"]["pointmap"]["val"]  # item 2: the held-out demo
    print(f"pointmap VAE held out: {vae}")  # pytest -s shows it
    assert vae["median_mm"] < 10.0, vae

    train, val = report["latents"]["train"], report["latents"]["val"]
    print(f"future pointmaps, training windows: {train}\nheld-out windows: {val}")
    assert train["pm_l1_mm"] < train["copy_last_pm_l1_mm"], train  # item 3, all pixels of the training windows
    assert val["pm_l1_moving_mm"] < val["copy_last_pm_l1_moving_mm"], val  # and the moving pixels held out
    assert val["pm_l1_moving_mm"] < val["copy_last_vae_pm_l1_moving_mm"], val
