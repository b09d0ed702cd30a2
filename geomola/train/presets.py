"""Common optimiser/loop settings per benchmark (the paper's hyper-parameter table), for preset factories.

Model owners build their presets from these so that the batch, lr and weight decay of a benchmark
live in one place: `MyConfig(kind="policy", **common_sections("rlbench"), model=...)`.
"""

from __future__ import annotations

from typing import Any

from geomola.train.config import DataConfig, OptimConfig, TrainConfig

_COMMON: dict[str, dict[str, Any]] = {
    # Tab. hyper_param: batch 240, lr 1e-4, wd 5e-4, Adam (RLBench); batch 5400, lr 3e-4, wd 5e-3 (CALVIN).
    "rlbench": {"optim": {"name": "adam", "lr": 1e-4, "weight_decay": 5e-4},
                "train": {"batch_size": 240, "epochs": 16000, "ckpt_every": 5000, "log_every": 100}},
    "calvin": {"optim": {"name": "adam", "lr": 3e-4, "weight_decay": 5e-3},
               "train": {"batch_size": 5400, "epochs": 90, "ckpt_every": 2000, "log_every": 50}},
    # not in the paper's table: our choice for the 2-arm ALOHA tasks
    "aloha": {"optim": {"name": "adamw", "lr": 1e-4, "weight_decay": 1e-4},
              "train": {"batch_size": 64, "steps": 100_000, "ckpt_every": 5000, "log_every": 100}},
    # toy scale for CPUs, CI and `geomola demo`
    "tiny": {"optim": {"name": "adam", "lr": 1e-3, "weight_decay": 0.0},
             "train": {"batch_size": 4, "steps": 20, "ckpt_every": 10, "log_every": 5, "keep_last": 2},
             "data": {"val_episodes": 1}},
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
