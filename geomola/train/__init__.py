"""The shared training framework of `geomola pretrain` and `geomola train-policy`.

How a model owner plugs in
--------------------------
1. Config: subclass `RunConfig` (it already has the `optim`, `train`, `data` sections), add your
   own sections with `Field(default_factory=...)` -- `Section` subclasses (pydantic, validated
   on assignment too) or plain nested dataclasses (validated when loaded) -- and register presets::

       class PolicyModel(Section):
           embedding_dim: int = 120
       class PolicyConfig(RunConfig):
           model: PolicyModel = Field(default_factory=PolicyModel)

       register_preset("policy", "tiny",
                       lambda: PolicyConfig(kind="policy", **common_sections("tiny"), model=PolicyModel(embedding_dim=32)))

   The CLI then calls `load_config("policy/tiny", config_file, {"optim.lr": 3e-4})`; unknown keys or
   wrong types raise `ConfigError` naming the key. `load_run_config(RUN)` rebuilds a run's config
   (import your module first so the kind is registered).

2. Data: a map-style Dataset whose items collate with the default collate (dicts of tensors,
   str, int); e.g. `geomola.data.windows.FrameWindowDataset` for pretraining. Split episodes
   with `geomola.data.sampling.split_episodes(len(ds), cfg.data.val_episodes, cfg.data.val_seed)`.

3. Loss: `loss_fn(batch, step) -> (loss, {name: float | 0-d tensor})`, a closure over your
   modules. The batch arrives on the device; `step` is the 1-based number of the optimiser step
   being computed. Call your modules directly: the Trainer puts all of them in one DDP wrapper
   whose forward is your loss_fn, so gradients are all-reduced across ranks.

4. Train::

       trainer = Trainer({"encoder": enc, "denoiser": den, "vae": frozen_vae}, loss_fn, train_set, cfg,
                         run_dir, val_set=val_set, hooks=[replace_dead_codes], resume=resume)
       result = trainer.fit()

   Every module in the dict is saved in `checkpoints/step-N/model.safetensors` (keys
   "name.param"); parameters with requires_grad are optimised. Hooks `hook(step, outputs)`
   (outputs: loss, metrics, batch) run on every rank after each optimiser step: reduce statistics
   with `all_reduce_sum` and make the same change on every rank (or `broadcast_` from rank 0).
   Modules you mark frozen (eval mode) keep that mode across validation.

   A run of several stages (e.g. VAEs, then the latent model) runs one Trainer per stage in a
   sub-folder, each with a copy of the config whose `train`/`optim` are that stage's:
   `Trainer(..., cfg.model_copy(update={"train": cfg.vae_train}), run / "vae")`.

5. Afterwards: `load_checkpoint(RUN, {"encoder": enc})` (latest step; or a step folder) loads
   weights; `read_weights(path)` gives the raw state dicts; `read_metrics(RUN)` the log records
   (`split` is "train" or "val"). Call `cleanup()` at process exit under torchrun.

Run folder: `config.yaml`, `metrics.jsonl`, `checkpoints/step-000123/{model.safetensors,state.pt}`,
`checkpoints/latest`. Resume restores weights, optimiser, scheduler, scaler, RNG (per rank) and
the sampler's mid-epoch position: on CPU the resumed losses equal an uninterrupted run's.
"""

from geomola.runs.checkpoint import (
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    load_weights_into,
    read_weights,
    resolve_checkpoint,
    save_checkpoint,
    save_weights,
    seed_everything,
)
from geomola.runs.config import (
    DataConfig,
    OptimConfig,
    RunConfig,
    Section,
    TrainConfig,
    load_config,
    load_run_config,
    parse_override,
    register_preset,
)
from geomola.runs.presets import common_sections
from geomola.runs.progress import Progress, track
from geomola.train.distributed import (
    all_reduce_mean,
    all_reduce_sum,
    barrier,
    broadcast_,
    cleanup,
    init_distributed,
    is_main,
    rank,
    world_size,
)
from geomola.train.loop import Trainer, TrainingDiverged, TrainResult
from geomola.train.metrics import MetricsWriter, read_metrics

__all__ = [
    "DataConfig",
    "MetricsWriter",
    "OptimConfig",
    "Progress",
    "RunConfig",
    "Section",
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "TrainingDiverged",
    "all_reduce_mean",
    "all_reduce_sum",
    "barrier",
    "broadcast_",
    "cleanup",
    "common_sections",
    "init_distributed",
    "is_main",
    "latest_checkpoint",
    "list_checkpoints",
    "load_checkpoint",
    "load_config",
    "load_run_config",
    "load_weights_into",
    "parse_override",
    "rank",
    "read_metrics",
    "read_weights",
    "resolve_checkpoint",
    "register_preset",
    "save_checkpoint",
    "save_weights",
    "seed_everything",
    "track",
    "world_size",
]
