"""Pretraining's future-prediction report on moving pixels: a tiny run of a few steps on the synthetic
box-pushing fixture, then `pretrain --eval` of it, both on training and held-out windows."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import geomola
from geomola.errors import ConfigError
from geomola.runs.config import load_run_config
from geomola.runs.layout import LATENT_DIR
from geomola.train.pretrain import evaluate_pretrain, run_pretrain

if str(Path(__file__).resolve().parents[2]) not in sys.path:
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from tests.fixtures.synthetic import write_synthetic_dataset  # noqa: E402
from tests.fixtures.tiny_models import tiny_pretrain_folder  # noqa: E402

torch.set_num_threads(1)
TAGS = ("", "copy_last_", "copy_last_vae_")  # the model, copy the last frame, the same through the VAE
MOVING_KEYS = ("pm_l1_moving_mm", "pm_median_moving_mm", "pm_l1_static_mm", "chamfer_moving_mm")


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A latents stage of 2 steps over the VAEs of a tiny run folder; one of 3 episodes held out."""
    root = tmp_path_factory.mktemp("moving")
    ds = geomola.open_dataset(write_synthetic_dataset(root / "ds", n_episodes=3, length=8, size=(32, 32)))
    vaes = tiny_pretrain_folder(ds, root / "vaes", val_episodes=1)
    cfg = load_run_config(vaes)
    cfg = cfg.model_copy(
        update={
            "train": cfg.train.model_copy(update={"steps": 2, "epochs": None, "batch_size": 4, "ckpt_every": 2}),
            "options": cfg.options.model_copy(
                update={"vae_run": str(vaes), "eval_windows": 4, "eval_batch": 2, "eval_steps": 2}
            ),
        }
    )
    out = root / "run"
    run_pretrain(cfg, ds.path, out, stage="latents", log=lambda line: None)
    return out


def test_eval_json_reports_moving_pixels_beside_both_references(run):
    ev = json.loads((run / LATENT_DIR / "eval.json").read_text())
    for split in ("train", "val"):
        r = ev[split]
        assert r["moving_threshold_m"] == 0.01
        assert 0.0 < r["moving_fraction"] < 0.5, r["moving_fraction"]  # the box moves, the floor does not
        for tag in TAGS:
            for key in MOVING_KEYS:
                assert tag + key in r, (split, tag + key)
        # copying the last frame is exact where nothing moves and wrong where the box moved
        assert r["copy_last_pm_l1_static_mm"] == pytest.approx(0.0, abs=0.05), r
        assert r["copy_last_pm_l1_moving_mm"] > 5.0, r
        assert np.isfinite(r["pm_l1_moving_mm"]) and np.isfinite(r["copy_last_vae_pm_l1_moving_mm"])


def test_eval_again_with_another_threshold(run):
    lines: list[str] = []
    report = evaluate_pretrain(run, log=lines.append, moving_threshold_m=0.03)
    ev = json.loads((run / LATENT_DIR / "eval.json").read_text())
    assert ev["val"]["copy_last_pm_l1_moving_mm"] == report["val"]["copy_last_pm_l1_moving_mm"]
    for split in ("train", "val"):
        assert ev[split]["moving_threshold_m"] == 0.03
        assert ev[split]["copy_last_pm_l1_moving_mm"] > 5.0
    moving = [line for line in lines if "moving pixels" in line]
    assert len(moving) == 2 and all("> 30 mm" in line and "VAE" in line for line in moving), lines
    before = evaluate_pretrain(run, log=lambda line: None, write=False)  # the run's own 1 cm, nothing written
    assert before["train"]["moving_fraction"] >= ev["train"]["moving_fraction"]
    assert json.loads((run / LATENT_DIR / "eval.json").read_text())["train"]["moving_threshold_m"] == 0.03
    with pytest.raises(ConfigError, match="threshold"):
        evaluate_pretrain(run, moving_threshold_m=0.0)


def test_cli_eval_takes_the_threshold(run):
    from typer.testing import CliRunner

    from geomola.cli.app import app

    res = CliRunner().invoke(app, ["pretrain", "--eval", str(run), "--moving-threshold", "0.02"])
    assert res.exit_code == 0, res.output
    assert "moving pixels" in res.output
    ev = json.loads((run / LATENT_DIR / "eval.json").read_text())
    assert ev["train"]["moving_threshold_m"] == ev["val"]["moving_threshold_m"] == 0.02


def test_eval_on_other_demos_writes_nothing(run, tmp_path):
    """`--eval RUN --data OTHER`: every episode of another dataset, one "other" split, the run folder untouched."""
    other = write_synthetic_dataset(tmp_path / "other", n_episodes=2, length=8, size=(32, 32), seed=5)
    before = (run / LATENT_DIR / "eval.json").read_text()
    lines: list[str] = []
    report = evaluate_pretrain(run, log=lines.append, data=[other])
    assert set(report) == {"other", "codebook"}
    r = report["other"]
    assert r["copy_last_pm_l1_static_mm"] == pytest.approx(0.0, abs=0.05) and r["copy_last_pm_l1_moving_mm"] > 5.0
    assert (run / LATENT_DIR / "eval.json").read_text() == before
    assert any(line.startswith("future pointmaps (other)") for line in lines), lines
    wrist = write_synthetic_dataset(tmp_path / "wrist", n_episodes=1, length=8, cameras=("wrist",), seed=5)
    with pytest.raises(ConfigError, match="no camera"):
        evaluate_pretrain(run, log=lines.append, data=[wrist])
