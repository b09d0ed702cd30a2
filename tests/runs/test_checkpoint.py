"""Checkpoints: weights round trip, RNG state round trip, atomicity under a crash, keep-last-N."""

from __future__ import annotations

import os
import random

import numpy as np
import pytest
import torch
from torch import nn

from geomola.errors import InputError
from geomola.runs import checkpoint as ck


def _modules(seed: int) -> dict[str, nn.Module]:
    torch.manual_seed(seed)
    lin = nn.Linear(3, 2)
    tied = nn.Sequential(nn.Linear(2, 2, bias=False), nn.BatchNorm1d(2))
    return {"enc": lin, "dec": tied}


def _equal(a: dict[str, nn.Module], b: dict[str, nn.Module]) -> bool:
    return all(
        torch.equal(x, y)
        for n in a
        for x, y in zip(a[n].state_dict().values(), b[n].state_dict().values(), strict=True)
    )


def test_weights_round_trip_with_named_modules(tmp_path):
    src, dst = _modules(0), _modules(1)
    assert not _equal(src, dst)
    ck.save_checkpoint(tmp_path, 5, src, {"note": "x"})
    state = ck.load_checkpoint(tmp_path, dst)
    assert _equal(src, dst) and state["step"] == 5 and state["note"] == "x"
    keys = set().union(
        *[{f"{n}.{k}" for k in sd} for n, sd in ck.read_weights(state["path"] + "/model.safetensors").items()]
    )
    assert "enc.weight" in keys and "dec.1.running_mean" in keys


def test_tied_weights_are_saved(tmp_path):
    a, b = nn.Linear(2, 2), nn.Linear(2, 2)
    b.weight = a.weight
    ck.save_weights(tmp_path / "w.safetensors", {"a": a, "b": b})
    w = ck.read_weights(tmp_path / "w.safetensors")
    assert torch.equal(w["a"]["weight"], w["b"]["weight"])


def test_rng_state_round_trip(tmp_path):
    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    np.random.randn()  # leave a cached gaussian in numpy's state
    ck.save_checkpoint(tmp_path, 1, {"m": nn.Linear(1, 1)}, {"rng": ck.capture_rng()})
    expected = (random.random(), np.random.randn(3).tolist(), torch.rand(3).tolist())
    random.seed(9), np.random.seed(9), torch.manual_seed(9)
    ck.restore_rng(ck.load_checkpoint(tmp_path)["rng"])
    assert (random.random(), np.random.randn(3).tolist(), torch.rand(3).tolist()) == expected


def test_crash_before_rename_keeps_previous_checkpoint(tmp_path, monkeypatch):
    first = _modules(0)
    ck.save_checkpoint(tmp_path, 1, first, {"v": 1})

    def boom(src, dst):
        raise OSError("simulated crash between temp write and rename")

    monkeypatch.setattr(ck.os, "replace", boom)
    with pytest.raises(OSError, match="simulated"):
        ck.save_checkpoint(tmp_path, 2, _modules(1), {"v": 2})
    monkeypatch.undo()
    assert ck.latest_checkpoint(tmp_path).name == "step-000001"
    restored = _modules(5)
    assert ck.load_checkpoint(tmp_path, restored)["v"] == 1 and _equal(first, restored)
    assert not any(p.name.startswith(".tmp") for p in (tmp_path / "checkpoints").iterdir())


def test_crash_before_latest_pointer_falls_back_to_complete_folders(tmp_path, monkeypatch):
    ck.save_checkpoint(tmp_path, 1, _modules(0), {"v": 1})
    real = os.replace
    calls = []

    def replace_once(src, dst):
        calls.append(dst)
        if str(dst).endswith("latest"):
            raise OSError("crash before the pointer moved")
        return real(src, dst)

    monkeypatch.setattr(ck.os, "replace", replace_once)
    with pytest.raises(OSError):
        ck.save_checkpoint(tmp_path, 2, _modules(1), {"v": 2})
    monkeypatch.undo()
    # the pointer still names step 1, which is complete and loadable
    assert ck.load_checkpoint(tmp_path)["v"] == 1
    (tmp_path / "checkpoints" / "latest").unlink()
    assert ck.load_checkpoint(tmp_path)["v"] == 2  # without a pointer: the highest complete step


def test_keep_last_and_resave_same_step(tmp_path):
    m = {"m": nn.Linear(1, 1)}
    for step in (1, 2, 3, 4):
        ck.save_checkpoint(tmp_path, step, m, {}, keep_last=2)
    assert [p.name for p in ck.list_checkpoints(tmp_path)] == ["step-000003", "step-000004"]
    ck.save_checkpoint(tmp_path, 4, m, {"again": True}, keep_last=2)
    assert ck.load_checkpoint(tmp_path)["again"] is True


def test_bad_inputs_name_the_file(tmp_path):
    with pytest.raises(InputError, match="no complete checkpoint"):
        ck.load_checkpoint(tmp_path)
    path = ck.save_checkpoint(tmp_path, 1, {"m": nn.Linear(2, 2)}, {})
    with pytest.raises(InputError, match="no weights for module 'other'"):
        ck.load_checkpoint(path, {"other": nn.Linear(2, 2)})
    with pytest.raises(InputError, match="do not fit"):
        ck.load_checkpoint(path, {"m": nn.Linear(3, 2)})
    weights = path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:20])
    with pytest.raises(InputError, match="model.safetensors"):
        ck.load_checkpoint(path, {"m": nn.Linear(2, 2)})
