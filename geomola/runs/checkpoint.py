"""Checkpoints in a run folder, written atomically, with RNG state for exact resume.

Layout::

    RUN/config.yaml                        effective config (see geomola.runs.config)
    RUN/metrics.jsonl                      one JSON record per logged step
    RUN/checkpoints/step-000123/model.safetensors   weights of every named module ("name.param")
    RUN/checkpoints/step-000123/state.pt   step, optimizer, scheduler, scaler, RNG, sampler, extra
    RUN/checkpoints/latest                 text file naming the newest complete step folder

A step folder is assembled under a temporary name and renamed into place; `latest` is replaced
after it. A crash at any point leaves the previous checkpoint loadable.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import save_file
from torch import nn

from geomola.errors import InputError

CKPT_DIR = "checkpoints"
WEIGHTS_NAME = "model.safetensors"
STATE_NAME = "state.pt"
LATEST_NAME = "latest"
FORMAT_VERSION = 1
_STEP_RE = re.compile(r"^step-(\d+)$")


def step_dir_name(step: int) -> str:
    """Folder name of the checkpoint at `step` (zero-padded so names sort by step)."""
    return f"step-{step:06d}"


# --- RNG ----------------------------------------------------------------------------------------


def capture_rng() -> dict[str, Any]:
    """The global RNG states of python, numpy, torch (and CUDA when in use), as torch-loadable values."""
    np_state = np.random.get_state(legacy=False)
    state = {
        "python": random.getstate(),
        "numpy": {
            "bit_generator": np_state["bit_generator"],
            "key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)),
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng(state: Mapping[str, Any]) -> None:
    """Set the global RNGs back to a `capture_rng()` result."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    npst = state["numpy"]
    np.random.set_state(
        {
            "bit_generator": npst["bit_generator"],
            "state": {"key": npst["key"].numpy().astype(np.uint32), "pos": npst["pos"]},
            "has_gauss": npst["has_gauss"],
            "gauss": npst["gauss"],
        }
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (all devices) with `seed`."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# --- weights ------------------------------------------------------------------------------------


def _flat_weights(modules: Mapping[str, nn.Module]) -> dict[str, torch.Tensor]:
    """All modules' state dicts as one flat 'name.key' dict on CPU; shared tensors are copied apart."""
    flat: dict[str, torch.Tensor] = {}
    seen: set[int] = set()
    for name, module in modules.items():
        if not name or "." in name:
            raise ValueError(f"module name {name!r} must be non-empty and contain no '.'")
        for key, tensor in module.state_dict().items():
            t = tensor.detach().cpu().contiguous()
            if t.untyped_storage().data_ptr() in seen:
                t = t.clone()  # tied or viewed tensors: safetensors refuses shared storage
            seen.add(t.untyped_storage().data_ptr())
            flat[f"{name}.{key}"] = t
    return flat


def save_weights(path: str | Path, modules: Mapping[str, nn.Module], metadata: Mapping[str, str] | None = None) -> Path:
    """Write the named modules' weights to one safetensors file (keys 'name.param')."""
    meta = {"modules": json.dumps(list(modules)), "format": str(FORMAT_VERSION), **(metadata or {})}
    save_file(_flat_weights(modules), str(path), metadata=meta)
    return Path(path)


def read_weights(path: str | Path) -> dict[str, dict[str, torch.Tensor]]:
    """State dicts per module name from a safetensors file written by `save_weights`."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "weights file is missing")
    try:
        out: dict[str, dict[str, torch.Tensor]] = {}
        with safe_open(str(path), framework="pt") as f:
            for key in f.keys():
                name, sub = key.split(".", 1)
                out.setdefault(name, {})[sub] = f.get_tensor(key)
            names = json.loads((f.metadata() or {}).get("modules", "[]"))
    except Exception as exc:  # safetensors raises its own error types for truncated files
        raise InputError(path, f"cannot read weights ({exc})") from None
    for name in names:  # modules without any tensors still appear
        out.setdefault(name, {})
    return out


def load_weights_into(path: str | Path, modules: Mapping[str, nn.Module], strict: bool = True) -> None:
    """Load a safetensors file's weights into the named modules (every module must be in the file)."""
    weights = read_weights(path)
    for name, module in modules.items():
        if name not in weights:
            raise InputError(path, f"holds no weights for module {name!r} (it has {sorted(weights)})")
        try:
            module.load_state_dict(weights[name], strict=strict)
        except RuntimeError as exc:
            raise InputError(path, f"weights of {name!r} do not fit the model: {exc}") from None


# --- checkpoints --------------------------------------------------------------------------------


def _ckpt_root(run_dir: str | Path) -> Path:
    return Path(run_dir) / CKPT_DIR


def _complete(folder: Path) -> bool:
    return (folder / WEIGHTS_NAME).is_file() and (folder / STATE_NAME).is_file()


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Complete checkpoint folders of a run, oldest first."""
    root = _ckpt_root(run_dir)
    if not root.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in root.iterdir() if (m := _STEP_RE.match(p.name)) and _complete(p)]
    return [p for _, p in sorted(found)]


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The newest complete checkpoint: the one `latest` names, else the highest step folder, else None."""
    root = _ckpt_root(run_dir)
    pointer = root / LATEST_NAME
    if pointer.is_file():
        target = root / pointer.read_text().strip()
        if _complete(target):
            return target
    found = list_checkpoints(run_dir)
    return found[-1] if found else None


def _write_text_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_checkpoint(
    run_dir: str | Path,
    step: int,
    modules: Mapping[str, nn.Module],
    state: Mapping[str, Any],
    keep_last: int | None = 3,
) -> Path:
    """Write checkpoint `step` (weights + `state`) atomically, point `latest` at it, prune to `keep_last`."""
    root = _ckpt_root(run_dir)
    root.mkdir(parents=True, exist_ok=True)
    for stale in root.glob(".tmp-*"):  # left by an earlier crash
        shutil.rmtree(stale, ignore_errors=True)
    final = root / step_dir_name(step)
    tmp = root / f".tmp-{final.name}-{os.getpid()}"
    tmp.mkdir()
    try:
        save_weights(tmp / WEIGHTS_NAME, modules, {"step": str(step)})
        torch.save({"format": FORMAT_VERSION, "step": step, **state}, tmp / STATE_NAME)
        if final.exists():  # re-saving a step (e.g. after resume): move the old one aside first
            old = root / f".tmp-old-{final.name}-{os.getpid()}"
            os.replace(final, old)
            shutil.rmtree(old, ignore_errors=True)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _write_text_atomic(root / LATEST_NAME, final.name + "\n")
    if keep_last:
        for old in list_checkpoints(run_dir)[:-keep_last]:
            if old != final:
                shutil.rmtree(old, ignore_errors=True)
    return final


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint folder from a run folder (its latest), a checkpoints folder, or a step folder."""
    path = Path(path)
    if _complete(path):
        return path
    for run in (path, path.parent):
        found = latest_checkpoint(run)
        if found is not None:
            return found
    raise InputError(path, "holds no complete checkpoint (expected RUN/checkpoints/step-*/)")


def load_checkpoint(
    path: str | Path,
    modules: Mapping[str, nn.Module] | None = None,
    strict: bool = True,
) -> dict[str, Any]:
    """Load weights into `modules` (if given) and return the checkpoint's state dict (step, optimizer, ...)."""
    folder = resolve_checkpoint(path)
    if modules:
        load_weights_into(folder / WEIGHTS_NAME, modules, strict=strict)
    try:
        state = torch.load(folder / STATE_NAME, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise InputError(folder / STATE_NAME, f"cannot read checkpoint state ({exc})") from None
    state["path"] = str(folder)
    return state
