"""Fit first: the tiny policy learns its own training demos at every keypose, the pose above the
cube included (issue 14, item 1: median below 1 cm and p90 below 2 cm at every index). Slow:
records 10 scripted transfer-cube demos at 64x64, trains the tiny no-latents policy on one thread
and evaluates it on its training episodes."""

from __future__ import annotations

import pytest
import torch

pytestmark = [pytest.mark.sim, pytest.mark.slow(minutes=5)]

# the ALOHA benchmark's policy input: 64x64 images (the cube covers 2x2 pixels), 8 samples a batch
FIT_OVERRIDES = {
    "model.image_size": 64,
    "train.batch_size": 8,
    "model.fps_ratio": 0.125,
    "model.no_latents": True,
    "train.epochs": None,
    "train.ckpt_every": 1_000_000,
    "train.log_every": 500,
    "data.val_episodes": 0,
}


def test_tiny_policy_fits_every_keypose_of_its_training_demos(tmp_path, gl_ok):
    import geomola
    from geomola.eval.offline import evaluate_offline, evaluation_samples
    from geomola.eval.policy_api import Policy
    from geomola.pipelines.aloha import AlohaSource
    from geomola.pipelines.driver import ConvertOptions, convert
    from geomola.runs.config import load_config
    from geomola.sim.recorder import record
    from geomola.train.policy import run_train_policy

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        raw = tmp_path / "raw" / "transfer-cube"
        record(raw, task="transfer-cube", episodes=10, seed=0, height=64, width=64, fps=25)
        convert(AlohaSource(), raw, tmp_path / "data", ConvertOptions(show_progress=False))
        cfg = load_config("policy/tiny", None, {**FIT_OVERRIDES, "train.steps": 4000})
        run_train_policy(cfg, tmp_path / "data", tmp_path / "policy", log=lambda m: None)
        policy = Policy.load(tmp_path / "policy", device="cpu")
        ds = geomola.open_dataset(tmp_path / "data")
        report = evaluate_offline(
            policy, evaluation_samples(policy, ds, "train", show_progress=False), show_progress=False
        )
    finally:
        torch.set_num_threads(threads)
    table = {
        k: (round(m.position_error_cm_median, 2), round(m.position_error_cm_p90, 2))
        for k, m in report.per_keypose.items()
    }
    print(f"per keypose index (median, p90) cm: {table}")  # pytest -s shows it
    assert len(table) >= 9  # start -> first keypose, ..., the pose above the cube (1), the grasp (2), ...
    # issue 14's bar at every index, the pose above the cube included: with the position pointer
    # measured 0.69 / 1.29 cm there, 0.32 / 0.50 cm at the grasp and at most 0.06 / 0.26 cm elsewhere
    # (seed 0); without the pointer some seeds kept the right arm's pose above the cube at one
    # constant guess (median 1.3 cm over both arms, p90 13 cm; benchmarks/RESULTS.md, the idx1 lottery)
    worst_median = max(m.position_error_cm_median for m in report.per_keypose.values())
    worst_p90 = max(m.position_error_cm_p90 for m in report.per_keypose.values())
    assert worst_median < 1.0 and worst_p90 < 2.0, table
