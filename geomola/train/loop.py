"""The one training loop shared by `geomola pretrain` and `geomola train-policy`.

`Trainer(modules, loss_fn, train_set, cfg, run_dir).fit()` owns everything that is not the model:
data loading with a resumable DDP sampler, the optimiser and schedule, gradient clipping, AMP,
DDP, logging to metrics.jsonl and a progress bar, validation, checkpoints and exact resume.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from geomola.data.sampling import ResumableSampler
from geomola.errors import ConfigError, GeomolaError
from geomola.runs.checkpoint import (
    capture_rng,
    latest_checkpoint,
    load_checkpoint,
    restore_rng,
    save_checkpoint,
    seed_everything,
)
from geomola.runs.config import CONFIG_NAME, OptimConfig, RunConfig
from geomola.runs.progress import Progress
from geomola.train import distributed as dist
from geomola.train.metrics import MetricsWriter, truncate_metrics

LossFn = Callable[[Any, int], tuple[torch.Tensor, Mapping[str, Any]]]
"""loss_fn(batch, step) -> (scalar loss, {name: float or 0-d tensor}); step is 1-based."""
StepHook = Callable[[int, dict[str, Any]], None]
"""on_step_end(step, outputs) with outputs = {"loss", "metrics", "batch"}; runs on every rank."""
ValFn = Callable[[int], Mapping[str, float]]
"""val_fn(step) -> {name: float}; runs on every rank under no_grad with modules in eval mode."""


class TrainingDiverged(GeomolaError):
    """The loss became NaN or infinite."""


# --- optimiser and schedule ---------------------------------------------------------------------


def build_optimizer(params: Iterable[Any], cfg: OptimConfig) -> torch.optim.Optimizer:
    """Adam or AdamW from the `optim` section (params may be tensors or param-group dicts)."""
    cls = torch.optim.AdamW if cfg.name == "adamw" else torch.optim.Adam
    params = list(params)
    fused = _can_fuse(params) if cfg.fused is None else cfg.fused
    return cls(params, lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, weight_decay=cfg.weight_decay, fused=fused)


def _can_fuse(params: list[Any]) -> bool:
    """Whether the fused Adam kernel applies (floating-point tensors on CPU or CUDA): on the tiny policy's
    103 small tensors it took a CPU step from 8.4 to 3.6 ms, the per-tensor loop being Python-bound."""
    tensors = [t for p in params for t in (p["params"] if isinstance(p, dict) else [p])]
    return bool(tensors) and all(t.is_floating_point() and t.device.type in ("cpu", "cuda") for t in tensors)


class LrFactor:
    """Multiplier of the base lr at a step: linear warm-up, then constant, cosine or linear decay to 0.

    The warm-up takes at most a quarter of the run, so that a short run of a preset (a test, a smoke
    run of a few dozen steps) is not all warm-up."""

    def __init__(self, schedule: str, warmup_steps: int, total_steps: int):
        self.schedule, self.total_steps = schedule, total_steps
        self.warmup_steps = min(warmup_steps, max(0, total_steps) // 4)

    def __call__(self, step: int) -> float:
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        if self.schedule == "constant":
            return 1.0
        span = max(1, self.total_steps - self.warmup_steps)
        frac = min(1.0, (step - self.warmup_steps) / span)
        return 0.5 * (1 + math.cos(math.pi * frac)) if self.schedule == "cosine" else 1.0 - frac


def build_scheduler(
    optimizer: torch.optim.Optimizer, cfg: OptimConfig, total_steps: int
) -> torch.optim.lr_scheduler.LambdaLR:
    """The lr schedule of the `optim` section, stepped once per optimiser step."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, LrFactor(cfg.schedule, cfg.warmup_steps, total_steps))


# --- helpers ------------------------------------------------------------------------------------


def move_to_device(batch: Any, device: torch.device, non_blocking: bool = False) -> Any:
    """`batch` with every tensor inside dicts/lists/tuples moved to `device` (other values untouched)."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=non_blocking)
    if isinstance(batch, Mapping):
        return {k: move_to_device(v, device, non_blocking) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)) and not isinstance(batch, str):
        return type(batch)(move_to_device(v, device, non_blocking) for v in batch)
    return batch


@contextlib.contextmanager
def forked_rng(seed: int) -> Iterator[None]:
    """Run a block with all global RNGs seeded to `seed`, restoring them afterwards (training unaffected)."""
    state = capture_rng()
    seed_everything(seed)
    try:
        yield
    finally:
        restore_rng(state)


@contextlib.contextmanager
def eval_mode(modules: Iterable[nn.Module]) -> Iterator[None]:
    """Every submodule in eval mode for a block, each restored to its own previous mode afterwards."""
    flags = [(m, m.training) for top in modules for m in top.modules()]
    for m, _ in flags:
        m.training = False
    try:
        yield
    finally:
        for m, was in flags:
            m.training = was


class _LossModule(nn.Module):
    """Holds every module so one DDP wrapper syncs all their gradients; forward is the loss_fn."""

    def __init__(self, modules: Mapping[str, nn.Module], loss_fn: LossFn):
        super().__init__()
        self.parts = nn.ModuleDict(dict(modules))
        self.loss_fn = loss_fn

    def forward(self, batch: Any, step: int) -> tuple[torch.Tensor, Mapping[str, Any]]:
        return self.loss_fn(batch, step)


class _Window:
    """Running sums of the per-step values between two log lines."""

    def __init__(self) -> None:
        self.sums: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self.steps = 0
        self.t0 = time.monotonic()

    def add(self, values: Mapping[str, Any]) -> None:
        self.steps += 1
        for k, v in values.items():
            v = v.detach().float() if isinstance(v, torch.Tensor) else float(v)  # summed on device: no sync
            self.sums[k] = self.sums[k] + v if k in self.sums else v
            self.counts[k] = self.counts.get(k, 0) + 1

    def means(self) -> dict[str, float]:
        return {k: float(v) / self.counts[k] for k, v in self.sums.items()}


@dataclass
class TrainResult:
    """What `fit` ends with: the step and epoch reached and the last logged train/val records."""

    step: int
    epoch: int
    run_dir: Path
    last_train: dict[str, Any] = field(default_factory=dict)
    last_val: dict[str, Any] = field(default_factory=dict)


# --- the trainer --------------------------------------------------------------------------------


class Trainer:
    """Trains named modules by minimising `loss_fn` over `train_set`, with resume, DDP and logging.

    modules: one nn.Module (saved as "model") or {name: module}; all are saved in checkpoints,
        parameters with requires_grad are optimised (or pass `param_groups`).
    loss_fn(batch, step): the batch arrives on the device; step counts from 1.
    val_set: validated with the same loss_fn (mean over batches and ranks), or pass `val_fn`.
    hooks: callables `hook(step, outputs)` or objects with `on_step_end(step, outputs)`, called on
        every rank after each optimiser step (e.g. codebook replacement; reduce across ranks inside).
    resume: continue from the run folder's latest checkpoint (a fresh start when there is none).
    """

    def __init__(
        self,
        modules: nn.Module | Mapping[str, nn.Module],
        loss_fn: LossFn,
        train_set: Dataset,
        cfg: RunConfig,
        run_dir: str | Path,
        *,
        val_set: Dataset | None = None,
        val_fn: ValFn | None = None,
        collate_fn: Callable[[list[Any]], Any] | None = None,
        hooks: Sequence[Any] = (),
        param_groups: Iterable[Any] | None = None,
        resume: bool = False,
    ):
        self.cfg, self.run_dir = cfg, Path(run_dir)
        self.modules: dict[str, nn.Module] = {"model": modules} if isinstance(modules, nn.Module) else dict(modules)
        self.loss_fn, self.val_set, self.val_fn = loss_fn, val_set, val_fn
        self.hooks = [getattr(h, "on_step_end", h) for h in hooks]
        self.resume = resume
        t = cfg.train
        self.device = dist.init_distributed(t.device)
        self.world = dist.world_size()
        if t.batch_size % self.world:
            raise ConfigError(f"train.batch_size={t.batch_size} is not divisible by the {self.world} DDP processes")
        self.batch_per_rank = t.batch_size // self.world
        for m in self.modules.values():
            m.to(self.device)

        if len(train_set) == 0:
            raise ConfigError("the training set is empty (check data.path and data.val_episodes)")
        # an IterableDataset (webdataset shards, geomola.data.wds_input) brings its own epoch/resume
        # position with ResumableSampler's interface as `.sampler`, and equal batches per rank
        iterable = isinstance(train_set, torch.utils.data.IterableDataset)
        self.sampler = train_set.sampler if iterable else ResumableSampler(len(train_set), shuffle=True, seed=t.seed)
        self.loader = self._loader(train_set, None if iterable else self.sampler, collate_fn)
        self.val_loader = None
        if val_set is not None and val_fn is None:
            val_iterable = isinstance(val_set, torch.utils.data.IterableDataset)
            val_sampler = None if val_iterable else ResumableSampler(len(val_set), shuffle=False)
            self.val_loader = self._loader(val_set, val_sampler, collate_fn)
        self.steps_per_epoch = math.ceil(self.sampler.num_samples / self.batch_per_rank)
        self.total_steps = t.steps if t.steps is not None else t.epochs * self.steps_per_epoch

        if param_groups is None:
            unique = {id(p): p for m in self.modules.values() for p in m.parameters() if p.requires_grad}
            param_groups = list(unique.values())
        else:
            param_groups = list(param_groups)
        if not param_groups:
            raise ConfigError("nothing to train: no module has parameters with requires_grad")
        self.params = [p for g in param_groups for p in (g["params"] if isinstance(g, dict) else [g])]
        self.optimizer = build_optimizer(param_groups, cfg.optim)
        self.scheduler = build_scheduler(self.optimizer, cfg.optim, self.total_steps)
        self.amp = t.amp and self.device.type == "cuda"
        self.amp_dtype = torch.bfloat16 if t.amp_dtype == "bf16" else torch.float16
        self.scaler = torch.amp.GradScaler("cuda") if self.amp and self.amp_dtype == torch.float16 else None

        self._wrapped = dist.wrap_ddp(_LossModule(self.modules, loss_fn), self.device, t.find_unused_parameters)
        self.step, self.epoch, self._consumed = 0, 0, 0
        self._last_lr = cfg.optim.lr
        self._metrics: MetricsWriter | None = None

    # -- set-up ----------------------------------------------------------------------------------

    def _loader(self, dataset: Dataset, sampler: ResumableSampler, collate_fn: Any) -> DataLoader:
        """A DataLoader over `dataset` in `sampler` order with its own generator (global RNG untouched)."""
        workers = self.cfg.train.num_workers
        return DataLoader(
            dataset,
            batch_size=self.batch_per_rank,
            sampler=sampler,
            num_workers=workers,
            persistent_workers=workers > 0,
            pin_memory=self.device.type == "cuda",
            collate_fn=collate_fn,
            drop_last=False,
            generator=torch.Generator().manual_seed(self.cfg.train.seed),
        )

    def _start(self) -> None:
        """Restore from the latest checkpoint (resume) or seed a fresh run; write config.yaml."""
        found = latest_checkpoint(self.run_dir)
        if found is not None and not self.resume:
            raise ConfigError(f"{self.run_dir}: already holds checkpoints; resume it or choose a new run folder")
        if dist.is_main():
            self.cfg.save(self.run_dir / CONFIG_NAME)
        if found is not None:
            state = load_checkpoint(found, self.modules)
            self.optimizer.load_state_dict(state["optimizer"])
            self.scheduler.load_state_dict(state["scheduler"])
            for factor in self.scheduler.lr_lambdas:  # a resume may extend train.steps: follow the new total
                if isinstance(factor, LrFactor):
                    factor.total_steps = self.total_steps
            if self.scaler is not None and state.get("scaler"):
                self.scaler.load_state_dict(state["scaler"])
            try:
                self.sampler.load_state_dict(state["sampler"])
            except ValueError as exc:
                raise ConfigError(f"{found}: cannot resume the data order: {exc}") from None
            self.step, self.epoch, self._consumed = int(state["step"]), self.sampler.epoch, self.sampler.start
            if dist.is_main():
                truncate_metrics(self.run_dir, self.step)
            rng = state["rng"]
            restore_rng(rng[dist.rank()] if len(rng) == self.world else rng[0])
        else:
            if dist.is_main():
                truncate_metrics(self.run_dir, 0)  # records of an attempt that never checkpointed
            seed_everything(self.cfg.train.seed + dist.rank())
        if dist.is_main():
            self._metrics = MetricsWriter(self.run_dir, tensorboard="tensorboard" in self.cfg.train.log)
        dist.barrier()

    # -- one step --------------------------------------------------------------------------------

    def _train_step(self, batch: Any) -> dict[str, Any]:
        """Forward, backward, clip, optimiser and schedule step; returns this step's values (tensors)."""
        batch = move_to_device(batch, self.device, non_blocking=self.device.type == "cuda")
        autocast = torch.autocast("cuda", dtype=self.amp_dtype) if self.amp else contextlib.nullcontext()
        with autocast:
            loss, metrics = self._wrapped(batch, self.step)
        (self.scaler.scale(loss) if self.scaler else loss).backward()
        values: dict[str, Any] = {"loss": loss.detach()}
        self._last_lr = self.optimizer.param_groups[0]["lr"]  # the lr this step uses
        clip = self.cfg.optim.grad_clip
        if clip:
            if self.scaler:
                self.scaler.unscale_(self.optimizer)
            values["grad_norm"] = torch.nn.utils.clip_grad_norm_(self.params, clip).detach()
        if self.scaler:
            self.scaler.step(self.optimizer)
            self.scaler.update()
        else:
            self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.scheduler.step()
        for hook in self.hooks:
            hook(self.step, {"loss": loss.detach(), "metrics": metrics, "batch": batch})
        values.update(metrics)
        return values

    # -- logging, validation, checkpoints -----------------------------------------------------------

    def _log(self, window: _Window, bar: Progress) -> dict[str, Any]:
        """Average the window over steps and ranks; rank 0 writes it to metrics.jsonl and the bar."""
        means = window.means()
        gathered = dist.all_gather_object(means)
        merged = {k: float(np.mean([g[k] for g in gathered if k in g])) for k in means}
        elapsed = time.monotonic() - window.t0
        record = {
            "split": "train",
            "step": self.step,
            "epoch": self.epoch,
            **merged,
            "lr": self._last_lr,
            "samples_per_s": window.steps * self.batch_per_rank * self.world / max(elapsed, 1e-9),
        }
        if not math.isfinite(merged.get("loss", 0.0)):
            raise TrainingDiverged(f"{self.run_dir}: loss is {merged['loss']} at step {self.step}")
        if self._metrics is not None:
            self._metrics.write(record)
            bar.log({k: v for k, v in record.items() if k != "split"})
        return record

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Validation values at the current step: `val_fn(step)` or the mean loss_fn over val_set."""
        with eval_mode(self.modules.values()), forked_rng(self.cfg.data.val_seed + dist.rank()):
            if self.val_fn is not None:
                return {k: float(v) for k, v in self.val_fn(self.step).items()}
            window = _Window()
            for batch in self.val_loader:
                batch = move_to_device(batch, self.device)
                loss, metrics = self.loss_fn(batch, self.step)
                window.add({"loss": loss, **metrics})
        gathered = dist.all_gather_object(window.means())
        return {k: float(np.mean([g[k] for g in gathered if k in g])) for k in gathered[0]}

    def save(self) -> Path | None:
        """Checkpoint the current step (every rank must call it; rank 0 writes)."""
        rng = dist.all_gather_object(capture_rng())
        path = None
        if dist.is_main():
            state = {
                "epoch": self.epoch,
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "scaler": self.scaler.state_dict() if self.scaler else None,
                "rng": rng,
                "sampler": self.sampler.state_dict(consumed=self._consumed),
                "world_size": self.world,
            }
            path = save_checkpoint(self.run_dir, self.step, self.modules, state, self.cfg.train.keep_last)
        dist.barrier()
        return path

    # -- the loop --------------------------------------------------------------------------------

    def fit(self) -> TrainResult:
        """Train until `train.steps` (or `train.epochs`) is reached; returns where it ended."""
        self._start()
        t = self.cfg.train
        result = TrainResult(self.step, self.epoch, self.run_dir)
        has_val = self.val_fn is not None or self.val_loader is not None
        if dist.is_main():
            where = f"resumed at step {self.step}" if self.step else "fresh start"
            print(
                f"train: {len(self.loader.dataset)} samples, batch {t.batch_size} ({self.batch_per_rank} x "
                f"{self.world} processes), {self.total_steps} steps on {self.device}, {where} -> {self.run_dir}",
                flush=True,
            )
            if t.amp and not self.amp:
                print("train.amp is set but the device is the CPU: training in float32", flush=True)
        try:
            with Progress(self.total_steps, "train", enabled=dist.is_main(), start=self.step) as bar:
                window = _Window()
                while self.step < self.total_steps:
                    self.sampler.set_epoch(self.epoch)
                    offset = self.sampler.start
                    self.loader.generator.manual_seed(t.seed * 100_003 + self.epoch)
                    for i, batch in enumerate(self.loader):
                        self.step += 1
                        window.add(self._train_step(batch))
                        self._consumed = min(offset + (i + 1) * self.batch_per_rank, self.sampler.num_samples)
                        bar.advance()
                        last = self.step >= self.total_steps
                        if self.step % t.log_every == 0 or last:
                            result.last_train = self._log(window, bar)
                            window = _Window()
                        if has_val and ((t.val_every and self.step % t.val_every == 0) or last):
                            result.last_val = {
                                "split": "val",
                                "step": self.step,
                                "epoch": self.epoch,
                                **self.validate(),
                            }
                            if self._metrics is not None:
                                self._metrics.write(result.last_val)
                                bar.log({k: v for k, v in result.last_val.items() if k != "split"})
                        if self.step % t.ckpt_every == 0 or last:
                            self.save()
                        if last:
                            break
                    else:
                        self.epoch, self._consumed = self.epoch + 1, 0
        finally:
            if self._metrics is not None:
                self._metrics.close()
        result.step, result.epoch = self.step, self.epoch
        return result
