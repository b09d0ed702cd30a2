"""Run config: presets, YAML/JSON round trip, dotted overrides, clear errors."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
from pydantic import Field

from geomola.errors import ConfigError
from geomola.runs.config import (
    RunConfig,
    Section,
    get_preset,
    load_config,
    load_run_config,
    parse_override,
    presets,
    register_preset,
)
from geomola.runs.presets import common_sections


class _Model(Section):
    width: int = 8
    branches: tuple[str, ...] = ("pointmap", "rgb")


@dataclass
class _Inner:
    depth: int = 2
    schedule: tuple[tuple[int, int], ...] = ((10, 2),)


@dataclass
class _Plain:
    """A model owner's plain dataclass section."""

    inner: _Inner = field(default_factory=_Inner)
    name: str = "plain"


class _ToyConfig(RunConfig):
    model: _Model = Field(default_factory=_Model)
    extra: _Plain = Field(default_factory=_Plain)


def _tiny() -> _ToyConfig:
    return _ToyConfig(kind="toytest", **common_sections("tiny"), model=_Model(width=4))


register_preset("toytest", "tiny", _tiny)
register_preset(
    "toytest", "wide", lambda: _ToyConfig(kind="toytest", **common_sections("rlbench"), model=_Model(width=64))
)


def test_presets_are_registered_and_fresh():
    assert presets("toytest") == {"toytest": ["tiny", "wide"]}
    a = get_preset("toytest/tiny")
    a.model.width = 99
    assert get_preset("tiny", kind="toytest").model.width == 4
    wide = load_config("toytest/wide")
    assert (wide.optim.lr, wide.optim.weight_decay, wide.train.batch_size) == (1e-4, 5e-4, 240)


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_round_trip_through_file(tmp_path, suffix):
    cfg = load_config(
        "toytest/tiny", None, {"optim.lr": 3e-4, "model.branches": ["pointmap"], "optim.betas": [0.8, 0.9]}
    )
    path = cfg.save(tmp_path / f"config{suffix}")
    again = load_config(None, path)
    assert again == cfg and isinstance(again, _ToyConfig)
    assert again.model.branches == ("pointmap",) and again.optim.betas == (0.8, 0.9)
    if suffix == ".yaml":
        assert load_run_config(tmp_path) == cfg


def test_file_then_overrides_order(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("optim:\n  lr: 0.01\ntrain:\n  batch_size: 16\n")
    cfg = load_config("toytest/tiny", f, {"optim.lr": 0.5})
    assert cfg.optim.lr == 0.5 and cfg.train.batch_size == 16 and cfg.train.steps == 20  # rest from the preset


def test_string_overrides_from_command_line():
    key, value = parse_override("optim.lr=1e-4")
    cfg = load_config(
        "toytest/tiny",
        None,
        dict([(key, value), parse_override("train.amp=true"), parse_override("optim.grad_clip=null")]),
    )
    assert cfg.optim.lr == 1e-4 and cfg.train.amp is True and cfg.optim.grad_clip is None


@pytest.mark.parametrize(
    "overrides,match",
    [
        ({"optim.lrr": 1.0}, "optim.lrr.*unknown key"),
        ({"nosuch.x": 1}, "'nosuch' is not a config section"),
        ({"train.batch_size": 2.5}, "train.batch_size"),
        ({"optim.name": "sgd"}, "optim.name"),
        ({"model.width": "wide"}, "model.width"),
        ({"optim.lr": -1.0}, "optim.lr"),
        ({"train.steps": None}, "train.steps or train.epochs"),
    ],
)
def test_override_errors_name_the_key(overrides, match):
    with pytest.raises(ConfigError, match=match):
        load_config("toytest/tiny", None, overrides)


def test_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("optim:\n  lr: 1\n  typo_key: 3\n")
    with pytest.raises(ConfigError, match=r"bad.yaml[\s\S]*optim.typo_key: unknown key"):
        load_config("toytest/tiny", bad)
    with pytest.raises(ConfigError, match="not found"):
        load_config("toytest/tiny", tmp_path / "missing.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config("toytest/tiny", tmp_path / "list.yaml")
    with pytest.raises(ConfigError, match="unknown preset"):
        load_config("toytest/huge")
    with pytest.raises(ConfigError, match="unknown run kind"):
        load_config("nokind/tiny")
    with pytest.raises(ConfigError, match="config.yaml is missing"):
        load_run_config(tmp_path)


def test_assignment_is_validated():
    cfg = get_preset("toytest/tiny")
    with pytest.raises(ValueError):
        cfg.train.batch_size = "many"


def test_plain_dataclass_sections(tmp_path):
    cfg = load_config("toytest/tiny", None, {"extra.inner.depth": 5, "extra.inner.schedule": [[100, 10], [1000, 50]]})
    assert isinstance(cfg.extra, _Plain) and cfg.extra.inner.depth == 5
    assert cfg.extra.inner.schedule == ((100, 10), (1000, 50))
    assert load_config(None, cfg.save(tmp_path / "config.yaml")) == cfg
    bad = tmp_path / "bad.yaml"
    bad.write_text("extra:\n  inner:\n    depht: 3\n")
    with pytest.raises(ConfigError, match="extra.inner.depht: unknown key"):
        load_config("toytest/tiny", bad)
    with pytest.raises(ConfigError, match="extra.inner.depth"):
        load_config("toytest/tiny", None, {"extra.inner.depth": "deep"})
