"""`--resume` reloads the run's saved config in both training commands; run kinds load without a trainer."""

from __future__ import annotations

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from geomola.cli.app import app
from geomola.errors import ConfigError
from geomola.runs.config import command_config, get_preset, load_config, load_run_config
from geomola.runs.policy_config import PolicyRunConfig


def _saved_pretrain(run):
    """A pretrain run folder whose saved config differs from every preset (rlbench preset, 16 codes)."""
    cfg = load_config("pretrain/rlbench", None, {"model.codebook.num_codes": 16, "options.stride": 3})
    cfg.save(run / "config.yaml")
    return cfg


def test_command_config_reloads_the_saved_config_and_applies_flags(tmp_path):
    saved = _saved_pretrain(tmp_path)
    cfg = command_config("pretrain", "tiny", None, {}, tmp_path, resume=True)
    assert cfg == saved and cfg.preset == "rlbench" and cfg.model.codebook.num_codes == 16
    cfg = command_config("pretrain", "tiny", None, {"train.steps": 7}, tmp_path, resume=True)
    assert cfg.train.steps == 7 and cfg.model.codebook.num_codes == 16
    fresh = command_config("pretrain", "tiny", None, {}, tmp_path, resume=False)
    assert (
        fresh.preset == "tiny"
        and fresh.model.codebook.num_codes == get_preset("pretrain/tiny").model.codebook.num_codes
    )
    with pytest.raises(ConfigError, match="is a 'pretrain' run, not a 'policy' run"):
        command_config("policy", "tiny", None, {}, tmp_path, resume=True)


def test_pretrain_resume_on_the_command_line_keeps_the_saved_config(tmp_path, monkeypatch):
    """`geomola pretrain --resume` (preset flag left at its default `tiny`) trains the saved config."""
    import geomola.train.pretrain as pretrain

    saved = _saved_pretrain(tmp_path)
    seen = {}
    monkeypatch.setattr(pretrain, "run_pretrain", lambda cfg, data, out, **kw: seen.update(cfg=cfg, kw=kw))
    result = CliRunner().invoke(
        app, ["pretrain", "--data", str(tmp_path / "ds"), "--out", str(tmp_path), "--resume", "--steps", "5"]
    )
    assert result.exit_code == 0, result.output
    assert seen["kw"]["resume"] is True
    assert seen["cfg"].model == saved.model and seen["cfg"].options == saved.options
    assert seen["cfg"].train.steps == 5 and seen["cfg"].train.epochs is None


def test_an_old_policy_config_with_options_cameras_loads_into_model_cameras(tmp_path):
    cfg = load_config("policy/tiny", None, {})
    data = cfg.to_dict()
    data["options"]["cameras"] = ["front", "wrist"]
    old = PolicyRunConfig.model_validate(data)
    assert old.model.cameras == ["front", "wrist"] and "cameras" not in old.options.model_dump()


def test_run_kinds_load_without_importing_a_trainer(tmp_path):
    """A fresh interpreter reads a policy run's config with geomola.train never imported."""
    load_config("policy/tiny", None, {}).save(tmp_path / "config.yaml")
    code = (
        "import sys; from geomola.runs.config import load_run_config; "
        f"cfg = load_run_config({str(tmp_path)!r}); "
        "print(cfg.kind, any(m.startswith('geomola.train') for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["policy", "False"]
    assert load_run_config(tmp_path).kind == "policy"
