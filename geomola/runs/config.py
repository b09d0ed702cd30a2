"""Typed run configuration: common sections, a preset registry per run kind, YAML round trip.

A run config is a tree of pydantic models that refuse unknown keys. Every kind of run
(`pretrain`, `policy`, ...) has a root class derived from `RunConfig`; its owner registers
named presets (`register_preset("policy", "tiny", factory)`). `load_config` starts from a
preset, overlays a YAML/JSON file, then dotted-key overrides, and validates the result once,
so a typo or a wrong type anywhere is a `ConfigError` naming the key.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from geomola.errors import ConfigError

CONFIG_NAME = "config.yaml"

C = TypeVar("C", bound="RunConfig")


class Section(BaseModel):
    """Base of every config section: unknown keys and wrong types are errors, also on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class OptimConfig(Section):
    """Optimiser and learning-rate schedule."""

    name: Literal["adam", "adamw"] = "adam"
    lr: float = Field(1e-4, gt=0)
    weight_decay: float = Field(0.0, ge=0)
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = Field(1e-8, gt=0)
    grad_clip: float | None = Field(1.0, description="max global grad norm; None or 0 disables clipping")
    schedule: Literal["constant", "cosine", "linear"] = "constant"
    warmup_steps: int = Field(0, ge=0, description="linear lr warm-up steps (at most a quarter of the run)")
    fused: bool | None = Field(
        False,
        description="fused Adam kernel (None: wherever it applies; False: the per-tensor loop). Off by default: "
        "1.15x on a tiny CPU step, but it rounds differently, and the tiny policy's fit is sensitive to that",
    )


class TrainConfig(Section):
    """Loop settings. `batch_size` is the global batch over all DDP ranks."""

    batch_size: int = Field(8, gt=0)
    steps: int | None = Field(None, gt=0, description="total optimiser steps; takes precedence over epochs")
    epochs: int | None = Field(None, gt=0)
    log_every: int = Field(10, gt=0)
    log: list[Literal["tensorboard"]] = Field(
        default_factory=list, description="loggers beside metrics.jsonl: tensorboard (RUN/tensorboard/)"
    )
    ckpt_every: int = Field(1000, gt=0)
    keep_last: int = Field(3, gt=0, description="checkpoints kept in the run folder")
    val_every: int = Field(0, ge=0, description="validate every N steps (and at the end); 0 = only at the end")
    seed: int = 0
    num_workers: int = Field(0, ge=0)
    amp: bool = Field(False, description="autocast on CUDA (ignored on CPU)")
    amp_dtype: Literal["bf16", "fp16"] = "bf16"
    device: str = Field("auto", description="'auto' (cuda when available), 'cpu', 'cuda'")
    find_unused_parameters: bool = Field(False, description="DDP: allow parameters without a gradient in a step")

    @model_validator(mode="after")
    def _length_given(self) -> TrainConfig:
        if self.steps is None and self.epochs is None:
            raise ValueError("set train.steps or train.epochs")
        return self


class DataConfig(Section):
    """Where the dataset is and how episodes are held out for validation."""

    path: str | None = None
    val_episodes: float = Field(0.1, ge=0, description="fraction (< 1) or count (>= 1) of held-out episodes")
    val_seed: int = 0


class RunConfig(Section):
    """Root of a run config: the kind and preset it came from plus the common sections.

    Model owners subclass it and add their own sections, as `Section` subclasses or plain
    (nested) dataclasses, with `Field(default_factory=...)`; both validate and round-trip.
    """

    kind: str
    preset: str = "custom"
    optim: OptimConfig = Field(default_factory=OptimConfig)
    train: TrainConfig = Field(default_factory=lambda: TrainConfig(steps=1000))
    data: DataConfig = Field(default_factory=DataConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict of every value (tuples become lists)."""
        return self.model_dump(mode="json")

    def to_yaml(self) -> str:
        """YAML text of the whole config, keys in declaration order."""
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    def save(self, path: str | Path) -> Path:
        """Write the config as YAML (or JSON for a .json path) atomically."""
        path = Path(path)
        text = json.dumps(self.to_dict(), indent=2) if path.suffix == ".json" else self.to_yaml()
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
        return path

    def with_overrides(self: C, overrides: Mapping[str, Any]) -> C:
        """A validated copy with dotted-key overrides applied."""
        return _validate(type(self), apply_overrides(self.to_dict(), overrides), "overrides")


# --- registry -----------------------------------------------------------------------------------

_KINDS: dict[str, type[RunConfig]] = {}
_PRESETS: dict[str, dict[str, Callable[[], RunConfig]]] = {}


def register_kind(kind: str, cls: type[RunConfig]) -> None:
    """Declare the root config class of a run kind (done implicitly by `register_preset`)."""
    if not (isinstance(cls, type) and issubclass(cls, RunConfig)):
        raise TypeError(f"config class for kind {kind!r} must subclass RunConfig, got {cls!r}")
    old = _KINDS.get(kind)
    if old is not None and old is not cls and old.__qualname__ != cls.__qualname__:
        raise ValueError(f"kind {kind!r} is already registered with {old.__qualname__}")
    _KINDS[kind] = cls
    _PRESETS.setdefault(kind, {})


def register_preset(kind: str, name: str, factory: Callable[[], RunConfig]) -> Callable[[], RunConfig]:
    """Register `factory` (no arguments -> a RunConfig subclass instance) as preset `kind/name`.

    The factory is called once here to check it and learn the kind's root class; returns it.
    """
    cfg = factory()
    if not isinstance(cfg, RunConfig):
        raise TypeError(f"preset {kind}/{name}: factory must return a RunConfig, got {type(cfg).__name__}")
    register_kind(kind, type(cfg))
    _PRESETS[kind][name] = factory
    return factory


def config_class(kind: str) -> type[RunConfig]:
    """The registered root config class of `kind`."""
    if kind not in _KINDS:
        known = ", ".join(sorted(_KINDS)) or "none (import the module that registers them)"
        raise ConfigError(f"unknown run kind {kind!r}; registered kinds: {known}")
    return _KINDS[kind]


def presets(kind: str | None = None) -> dict[str, list[str]]:
    """Registered preset names per kind (only `kind` when given)."""
    kinds = [kind] if kind else sorted(_PRESETS)
    return {k: sorted(_PRESETS.get(k, {})) for k in kinds}


def get_preset(preset: str, kind: str | None = None) -> RunConfig:
    """A fresh config of preset `kind/name` (`preset` may be 'kind/name', or a bare name with `kind`
    or one that only one kind defines)."""
    if "/" in preset:
        kind, name = preset.split("/", 1)
    else:
        name = preset
        if kind is None:
            owners = [k for k, names in _PRESETS.items() if name in names]
            if len(owners) != 1:
                where = f"kinds {owners}" if owners else "no kind"
                raise ConfigError(f"preset {name!r} is defined by {where}; name it as KIND/{name}")
            kind = owners[0]
    config_class(kind)
    if name not in _PRESETS[kind]:
        raise ConfigError(f"unknown preset {name!r} for {kind}; known: {', '.join(sorted(_PRESETS[kind])) or 'none'}")
    cfg = _PRESETS[kind][name]()
    return cfg.model_copy(update={"kind": kind, "preset": name})


# --- loading ------------------------------------------------------------------------------------


def parse_override(text: str) -> tuple[str, Any]:
    """Parse a command-line override 'a.b=VALUE' (VALUE read as YAML: 3, 1e-4, true, [1, 2], null)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key.path=value")
    key, raw = text.split("=", 1)
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    return key.strip(), value


def apply_overrides(data: dict[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Set dotted keys in a nested dict (a copy); a key whose parent is not a section is an error."""
    out = json.loads(json.dumps(data))
    for key, value in overrides.items():
        parts = key.split(".")
        node = out
        for i, part in enumerate(parts[:-1]):
            child = node.get(part)
            if not isinstance(child, dict):
                where = ".".join(parts[: i + 1])
                raise ConfigError(f"override {key!r}: {where!r} is not a config section")
            node = child
        if parts[-1] not in node:
            raise ConfigError(f"override {key!r}: unknown key; known here: {', '.join(sorted(node))}")
        node[parts[-1]] = value
    return out


def deep_merge(base: dict[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """`base` with `update` merged in recursively (sections merge, values replace)."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a YAML or JSON config file into a dict, with an error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = yaml.safe_load(path.read_text())  # YAML is a superset of JSON
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML/JSON ({exc})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: must hold a mapping of sections, got {type(data).__name__}")
    return data


def _validate(cls: type[C], data: Mapping[str, Any], source: str) -> C:
    """Validate `data` as `cls`, turning pydantic's errors into one ConfigError naming each key."""
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            key = ".".join(str(p) for p in err["loc"]) or "(root)"
            got = "" if err["type"] == "missing" else f" (got {err.get('input')!r})"
            unknown = err["type"] in ("extra_forbidden", "unexpected_keyword_argument")
            msg = "unknown key" if unknown else err["msg"]
            lines.append(f"  {key}: {msg}{got}")
        raise ConfigError(f"invalid config from {source}:\n" + "\n".join(lines)) from None


def load_config(
    preset: str | None,
    config_file: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
    *,
    kind: str | None = None,
) -> RunConfig:
    """The effective config: preset defaults, then `config_file`, then dotted `overrides`.

    `preset` is 'kind/name' or a name (with `kind`); None takes kind and preset from the file
    (a run's `config.yaml` reloads exactly that run's config).
    """
    file_data = read_config_file(config_file) if config_file is not None else {}
    if preset is None:
        kind = kind or file_data.get("kind")
        if not kind:
            raise ConfigError(f"{config_file or 'config'}: no preset given and no 'kind' in the file")
        base = config_class(kind)
        name = file_data.get("preset")
        start = get_preset(name, kind).to_dict() if name in _PRESETS.get(kind, {}) else {"kind": kind}
    else:
        start_cfg = get_preset(preset, kind)
        base, kind, start = type(start_cfg), start_cfg.kind, start_cfg.to_dict()
    if file_data.get("kind", kind) != kind:
        raise ConfigError(f"{config_file}: is a {file_data['kind']!r} config, expected {kind!r}")
    merged = deep_merge(start, file_data)
    source = "preset" + (f" + {config_file}" if config_file else "")
    cfg = _validate(base, merged, source)  # file keys checked before overrides touch them
    if overrides:
        cfg = _validate(base, apply_overrides(cfg.to_dict(), overrides), f"{source} + overrides")
    return cfg


def load_run_config(run_dir: str | Path) -> RunConfig:
    """The effective config saved in a run folder (`RUN/config.yaml`): no flags needed."""
    path = Path(run_dir) / CONFIG_NAME
    if not path.is_file():
        raise ConfigError(f"{run_dir}: not a run folder ({CONFIG_NAME} is missing)")
    return load_config(None, path)


def command_config(
    kind: str,
    preset: str,
    config_file: str | Path | None,
    overrides: Mapping[str, Any],
    run_dir: str | Path,
    resume: bool,
) -> RunConfig:
    """The config a training command starts from: with `resume` and a saved `RUN/config.yaml`, that
    config (plus `overrides`); else preset `kind/preset`, then `config_file`, then `overrides`."""
    saved = Path(run_dir) / CONFIG_NAME
    if resume and saved.is_file():
        cfg = load_run_config(run_dir)
        if cfg.kind != kind:
            raise ConfigError(f"{saved}: is a {cfg.kind!r} run, not a {kind!r} run")
        return cfg.with_overrides(overrides) if overrides else cfg
    return load_config(f"{kind}/{preset}", config_file, overrides)
