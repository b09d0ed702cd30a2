"""The Trainer on a tiny linear regression: loss falls, exact resume, validation, hooks, epochs."""

from __future__ import annotations

import math

import pytest
import torch
from pydantic import Field
from torch import nn
from torch.utils.data import Dataset

from geomola.errors import ConfigError
from geomola.runs.checkpoint import list_checkpoints
from geomola.runs.config import RunConfig, Section, TrainConfig
from geomola.train import Trainer, read_metrics

torch.set_num_threads(1)


class _Regression(Dataset):
    """y = x @ [1, -2, 0.5] + 0.3 with small noise, fixed by a seed."""

    def __init__(self, n: int, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.x = torch.randn(n, 3, generator=g)
        self.y = self.x @ torch.tensor([1.0, -2.0, 0.5]) + 0.3 + 0.01 * torch.randn(n, generator=g)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"x": self.x[i], "y": self.y[i]}


class _Toy(Section):
    noise: float = 0.05


class _LoopConfig(RunConfig):
    model: _Toy = Field(default_factory=_Toy)


def _cfg(**train) -> _LoopConfig:
    base = {"batch_size": 4, "steps": 12, "log_every": 1, "ckpt_every": 4, "seed": 7, **train}
    return _LoopConfig(kind="looptest", optim={"lr": 0.05, "grad_clip": 1.0}, train=TrainConfig(**base))


def _setup(cfg: _LoopConfig):
    torch.manual_seed(0)
    model = nn.Linear(3, 1)

    def loss_fn(batch, step):
        x = batch["x"] + cfg.model.noise * torch.randn_like(batch["x"])  # uses the global RNG
        err = model(x).squeeze(-1) - batch["y"]
        return (err**2).mean(), {"mae": err.abs().mean().item()}

    return model, loss_fn


def _train(run, cfg, data, resume=False, **kw):
    model, loss_fn = _setup(cfg)
    result = Trainer(model, loss_fn, data, cfg, run, resume=resume, **kw).fit()
    return model, result


def _losses(run) -> dict[int, float]:
    return {r["step"]: r["loss"] for r in read_metrics(run) if r["split"] == "train"}


def test_loss_falls_and_run_folder_is_complete(tmp_path):
    cfg = _cfg(steps=60, log_every=10, ckpt_every=30)
    _, result = _train(tmp_path, cfg, _Regression(32))
    losses = _losses(tmp_path)
    assert sorted(losses) == [10, 20, 30, 40, 50, 60]
    assert losses[60] < 0.1 * losses[10]
    assert result.step == 60 and result.epoch == (60 - 1) // (32 // 4)  # 0-based epoch of the last step
    rec = read_metrics(tmp_path)[-1]
    assert {"lr", "samples_per_s", "grad_norm", "mae", "epoch"} <= set(rec)
    assert (tmp_path / "config.yaml").is_file()
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step-000030", "step-000060"]


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_mid_epoch_gives_identical_losses(tmp_path, workers):
    data = _Regression(20)  # 5 steps per epoch: the break at step 7 is mid-epoch
    full_model, _ = _train(tmp_path / "full", _cfg(num_workers=workers), data)
    _train(tmp_path / "cut", _cfg(steps=7, num_workers=workers), data)  # workers prefetch past step 7
    resumed_model, result = _train(tmp_path / "cut", _cfg(num_workers=workers), data, resume=True)
    full, cut = _losses(tmp_path / "full"), _losses(tmp_path / "cut")
    assert sorted(cut) == list(range(1, 13))  # no step logged twice
    assert cut == full  # bit-identical, including steps 8..12 after the resume
    assert result.step == 12
    for a, b in zip(full_model.parameters(), resumed_model.parameters(), strict=True):
        assert torch.equal(a, b)


def test_existing_run_needs_resume(tmp_path):
    _train(tmp_path, _cfg(steps=4), _Regression(8))
    with pytest.raises(ConfigError, match="already holds checkpoints"):
        _train(tmp_path, _cfg(steps=8), _Regression(8))


def test_validation_is_logged_and_does_not_perturb_training(tmp_path):
    data, val = _Regression(20), _Regression(6, seed=1)
    _train(tmp_path / "plain", _cfg(), data)
    _train(tmp_path / "val", _cfg(val_every=5), data, val_set=val)
    assert _losses(tmp_path / "plain") == _losses(tmp_path / "val")
    vals = [r for r in read_metrics(tmp_path / "val") if r["split"] == "val"]
    assert [r["step"] for r in vals] == [5, 10, 12] and all(r["loss"] > 0 for r in vals)
    custom = _train(tmp_path / "fn", _cfg(steps=3), data, val_fn=lambda step: {"score": float(step)})[1]
    assert custom.last_val["score"] == 3.0


def test_hooks_see_every_step_and_epochs_mode(tmp_path):
    seen = []

    class Counter:
        def on_step_end(self, step, outputs):
            seen.append((step, outputs["batch"]["x"].shape[0], float(outputs["loss"]) > 0))

    cfg = _cfg(steps=None, epochs=2, ckpt_every=100)
    _, result = _train(tmp_path, cfg, _Regression(10), hooks=[Counter()])
    # 10 samples, batch 4: 3 steps per epoch (4, 4, 2) -> 6 steps
    assert [s for s, _, _ in seen] == [1, 2, 3, 4, 5, 6]
    assert [n for _, n, _ in seen] == [4, 4, 2, 4, 4, 2] and all(p for _, _, p in seen)
    assert result.epoch == 1 and result.step == 6


def test_warmup_is_at_most_a_quarter_of_the_run():
    from geomola.train.loop import LrFactor

    short = LrFactor("cosine", 500, 20)  # the tiny policy preset's 500 steps in a 20-step run: 5 steps
    assert [short(s) for s in range(5)] == pytest.approx([0.2, 0.4, 0.6, 0.8, 1.0])
    assert short(5) == pytest.approx(1.0)
    long = LrFactor("cosine", 500, 4000)
    assert long(499) == pytest.approx(1.0) and long(249) == pytest.approx(0.5)


def test_warmup_then_cosine_schedule(tmp_path):
    cfg = _cfg(steps=10, ckpt_every=100)
    cfg.optim.schedule, cfg.optim.warmup_steps = "cosine", 2
    _train(tmp_path, cfg, _Regression(8))
    lrs = [r["lr"] for r in read_metrics(tmp_path)]
    # the lr used by step s: warm-up 1/2, 2/2, then 0.5 (1 + cos(pi (s - 3) / 8)) for s = 3..10
    expected = [0.5, 1.0] + [0.5 * (1 + math.cos(math.pi * (s - 3) / 8)) for s in range(3, 11)]
    assert lrs == pytest.approx([0.05 * f for f in expected])


def test_adam_is_fused_where_it_applies_and_matches_the_per_tensor_loop():
    from geomola.runs.config import OptimConfig
    from geomola.train.loop import build_optimizer

    torch.manual_seed(0)
    results = {}
    for fused in (None, False):
        torch.manual_seed(0)
        model = nn.Linear(3, 2)
        opt = build_optimizer(model.parameters(), OptimConfig(lr=0.1, fused=fused))
        assert opt.param_groups[0]["fused"] is (fused is None)
        for _ in range(5):
            opt.zero_grad()
            model(torch.ones(4, 3)).square().sum().backward()
            opt.step()
        results[fused] = model.weight.detach().clone()
    torch.testing.assert_close(results[None], results[False])
    ints = [torch.zeros(2, dtype=torch.long)]
    from geomola.train.loop import _can_fuse

    assert not _can_fuse(ints) and not _can_fuse([])
