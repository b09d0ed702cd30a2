"""`geomola pretrain` flags reach the run config: --vae-steps sets the steps of both VAEs (issue 13 item 14)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from geomola.cli.app import app

runner = CliRunner()


@pytest.fixture
def captured(monkeypatch):
    """The config `geomola pretrain` would train with (training itself replaced by a recorder)."""
    import geomola.train.pretrain as pretrain

    seen = {}
    monkeypatch.setattr(pretrain, "run_pretrain", lambda cfg, data, out, **kw: seen.setdefault("cfg", cfg))
    return seen


@pytest.mark.parametrize("preset", ["tiny", "rlbench"])
def test_vae_steps_apply_to_the_rgb_vae_too(captured, tmp_path, preset):
    r = runner.invoke(
        app,
        ["pretrain", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--preset", preset, "--vae-steps", "7"],
    )
    assert r.exit_code == 0, r.output
    cfg = captured["cfg"]
    assert (cfg.vae_train.steps, cfg.options.rgb_vae_steps) == (7, 7)  # tiny's preset says 200 for the RGB VAE


def test_without_vae_steps_the_preset_decides(captured, tmp_path):
    r = runner.invoke(app, ["pretrain", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--preset", "tiny"])
    assert r.exit_code == 0, r.output
    assert (captured["cfg"].vae_train.steps, captured["cfg"].options.rgb_vae_steps) == (1500, 200)


def test_moving_threshold_reaches_the_config(captured, tmp_path):
    args = ["pretrain", "--data", str(tmp_path), "--out", str(tmp_path / "run")]
    r = runner.invoke(app, [*args, "--moving-threshold", "0.025"])
    assert r.exit_code == 0, r.output
    assert captured["cfg"].options.moving_threshold_m == 0.025
    captured.clear()
    assert runner.invoke(app, args).exit_code == 0
    assert captured["cfg"].options.moving_threshold_m == 0.01  # the default: 1 cm
    r = runner.invoke(app, [*args, "--out", str(tmp_path / "other"), "--moving-threshold", "0"])
    assert r.exit_code != 0 and "moving_threshold_m" in str(r.exception or r.output)
