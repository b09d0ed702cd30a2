"""Every run preset in one place: the `pretrain` and `policy` presets (tiny, rlbench, calvin, aloha).

A preset = the benchmark's common optimiser/loop settings (the paper's hyper-parameter table,
`common_sections`, shared by both kinds), the model shapes of `geomola.models.pretrain_presets` /
`geomola.models.policy_presets`, and the pretraining stage tables below. Importing this module
registers both kinds, so a run folder's config loads without importing any trainer.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from geomola.models import policy_presets, pretrain_presets
from geomola.runs.config import DataConfig, OptimConfig, TrainConfig, register_preset
from geomola.runs.policy_config import POLICY_KIND, PolicyRunConfig
from geomola.runs.pretrain_config import PRETRAIN_KIND, PretrainConfig, PretrainOptions

_COMMON: dict[str, dict[str, Any]] = {
    # Tab. hyper_param: batch 240, lr 1e-4, wd 5e-4, Adam (RLBench); batch 5400, lr 3e-4, wd 5e-3 (CALVIN).
    "rlbench": {
        "optim": {"name": "adam", "lr": 1e-4, "weight_decay": 5e-4},
        "train": {"batch_size": 240, "epochs": 16000, "ckpt_every": 5000, "log_every": 100},
    },
    "calvin": {
        "optim": {"name": "adam", "lr": 3e-4, "weight_decay": 5e-3},
        "train": {"batch_size": 5400, "epochs": 90, "ckpt_every": 2000, "log_every": 50},
    },
    # not in the paper's table: our choice for the 2-arm ALOHA tasks
    "aloha": {
        "optim": {"name": "adamw", "lr": 1e-4, "weight_decay": 1e-4},
        "train": {"batch_size": 64, "steps": 100_000, "ckpt_every": 5000, "log_every": 100},
    },
    # toy scale for CPUs, CI and `geomola demo`
    "tiny": {
        "optim": {"name": "adam", "lr": 1e-3, "weight_decay": 0.0},
        "train": {"batch_size": 4, "steps": 20, "ckpt_every": 10, "log_every": 5, "keep_last": 2},
        "data": {"val_episodes": 1},
    },
}


def common_sections(name: str) -> dict[str, Any]:
    """Fresh `optim`, `train`, `data` section objects of benchmark `name` (rlbench, calvin, aloha, tiny)."""
    if name not in _COMMON:
        raise KeyError(f"no common settings named {name!r}; known: {', '.join(sorted(_COMMON))}")
    spec = _COMMON[name]
    return {
        "optim": OptimConfig(**spec.get("optim", {})),
        "train": TrainConfig(**spec.get("train", {})),
        "data": DataConfig(**spec.get("data", {})),
    }


_VAE_TRAIN = {  # VAE stage loop settings per preset (the paper fine-tunes "for a few epochs")
    "tiny": dict(
        optim=dict(lr=2e-3, schedule="cosine", warmup_steps=50),
        train=dict(batch_size=8, steps=1500, log_every=50, ckpt_every=1500, keep_last=1),
    ),
    "rlbench": dict(optim=dict(lr=1e-4), train=dict(batch_size=32, steps=20000, log_every=100, ckpt_every=2000)),
    "calvin": dict(optim=dict(lr=1e-4), train=dict(batch_size=32, steps=20000, log_every=100, ckpt_every=2000)),
    "aloha": dict(optim=dict(lr=1e-4), train=dict(batch_size=32, steps=20000, log_every=100, ckpt_every=2000)),
}
_LATENT_TRAIN = {  # stage latents loop overrides of the shared per-benchmark settings
    "tiny": dict(
        optim=dict(lr=1e-3, schedule="cosine", warmup_steps=20),
        train=dict(batch_size=8, steps=2000, epochs=None, log_every=100, ckpt_every=2000, val_every=0, keep_last=1),
    ),
}
_OPTIONS = {  # tiny: a short RGB VAE (it only seeds the pointmap VAE), 4-frame stride, cached latents, and
    # one thread: its steps ran no faster on two (VAE) or slower (latent model; benchmarks/RESULTS.md)
    "tiny": dict(rgb_vae_steps=200, stride=4, cache_latents=True, max_threads=1),
}


def _preset_factory(name: str) -> Callable[[], PretrainConfig]:
    """A factory of preset `name`: model shapes from pretrain_presets, loops from the tables above."""

    def make() -> PretrainConfig:
        common = common_sections(name)
        over = _LATENT_TRAIN.get(name, {})
        optim = OptimConfig(**{**common["optim"].model_dump(), **over.get("optim", {})})
        train = TrainConfig(**{**common["train"].model_dump(), **over.get("train", {})})
        vt = _VAE_TRAIN[name]
        return PretrainConfig(
            kind="pretrain",
            optim=optim,
            train=train,
            data=common["data"],
            model=pretrain_presets.get_preset(name),
            vae_optim=OptimConfig(**vt["optim"]),
            vae_train=TrainConfig(**vt["train"]),
            options=PretrainOptions(**_OPTIONS.get(name, {})),
        )

    return make


# policy-only changes to the shared optimiser settings: on the 10-demo ALOHA fit (issue 14) cosine
# decay took the median error at the fixed keyposes from 0.10-0.38 cm to 0.02-0.07 cm; without a
# warm-up, lr 1e-3 from the first step left the pose above the cube at one constant guess in four of
# four runs (right arm 6-14 cm off on its own training demos), 500 warm-up steps fit it (0.43/1.05 cm)
POLICY_OPTIM: dict[str, dict[str, Any]] = {"tiny": {"schedule": "cosine", "warmup_steps": 500}}
# policy-only loop settings: the ALOHA closed loop (issue 14) was measured at batch 8 (the shared tiny 4
# is the pretraining CI size)
POLICY_TRAIN: dict[str, dict[str, Any]] = {"tiny": {"batch_size": 8}}


def _factory(name: str) -> Callable[[], PolicyRunConfig]:
    def make() -> PolicyRunConfig:
        sections = common_sections(name)
        sections["optim"] = sections["optim"].model_copy(update=POLICY_OPTIM.get(name, {}))
        sections["train"] = sections["train"].model_copy(update=POLICY_TRAIN.get(name, {}))
        return PolicyRunConfig(kind=POLICY_KIND, preset=name, **sections, model=policy_presets.preset(name))

    return make


for _name in pretrain_presets.PRESETS:
    register_preset(PRETRAIN_KIND, _name, _preset_factory(_name))
for _name in policy_presets.PRESETS:
    register_preset(POLICY_KIND, _name, _factory(_name))
