"""`geomola train-policy`: the latent-conditioned 3D diffusion policy on the shared Trainer.

The run config (`geomola.runs.PolicyRunConfig`, kind "policy") holds the model section (filled
from the dataset: cameras, arms, workspace bounds; and from the pretraining run: code positions,
code size, codebook size) and the options (which pretraining run, augmentation), so evaluation
and `geomola.Policy.load` need no flag repeated. Motion-latent codes of every observed frame are
computed once with the pretraining run's frozen encoder and codebook (`geomola.runs.codes`), the
codebook is copied into the policy, and what rebuilds that frozen model is copied into
POLICY/latent_run/, so the policy folder works alone (after a move, without the pretraining run).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from geomola.data.dataset import open_dataset
from geomola.data.wds_meta import open_export
from geomola.data.wds_shards import is_webdataset_path
from geomola.errors import ConfigError
from geomola.models.policy import Policy3D
from geomola.runs.checkpoint import seed_everything
from geomola.runs.config import CONFIG_NAME
from geomola.runs.latent_run import copy_latent_run, load_run, policy_latent_run
from geomola.runs.layout import POLICY_LATENT_DIR, stored_path
from geomola.runs.policy_config import PolicyRunConfig
from geomola.runs.sample_spec import check_spec, policy_spec
from geomola.runs.samples import fill_policy_from_dataset, policy_sets, run_split
from geomola.train import distributed as dist
from geomola.train.loop import Trainer
from geomola.train.wds_sets import policy_streams


def build_policy(cfg: PolicyRunConfig) -> Policy3D:
    """A fresh policy of the run's model section."""
    return Policy3D(cfg.model)


# ----------------------------------------------------------------------------- entry point


def run_train_policy(
    cfg: PolicyRunConfig,
    data_path: str | Path,
    out: str | Path,
    latents: str | Path | None = None,
    resume: bool = False,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train the policy on the dataset at data_path into the run folder out; returns the last metrics.

    A fresh run without `model.condition` gets the default (`PolicyConfig.with_default_condition`:
    "latents", or "language" with no_latents); a resumed one keeps what its config.yaml says. The
    pretraining run is `latents`, else the run folder's own copy (out/latent_run/, on resume),
    else `options.latents`; what rebuilds it is copied into out/latent_run/.
    """
    out = Path(out)
    if not (resume and (out / CONFIG_NAME).is_file()):  # a resumed run saved before `condition` keeps "both"
        cfg = cfg.model_copy(update={"model": cfg.model.with_default_condition()})
    dist.init_distributed(cfg.train.device)
    wds = is_webdataset_path(str(data_path))  # webdataset shards of `geomola export webdataset --for policy`
    ds = open_export(str(data_path)) if wds else open_dataset(data_path)
    source = None
    if not cfg.model.reads_latents:
        latents = None
    elif latents is None:
        if cfg.options.latents is None and not (out / POLICY_LATENT_DIR).is_dir():
            raise ConfigError(
                f"the policy conditioned on {cfg.model.conditioning!r} needs --latents RUN (or pass --no-latents)"
            )
        source = policy_latent_run(out, cfg.options.latents)
    else:
        source = Path(latents)
    run = load_run(source) if source is not None else None
    if latents is not None:  # a copy inside out/ keeps the path it was copied from
        cfg = cfg.model_copy(update={"options": cfg.options.model_copy(update={"latents": stored_path(latents)})})
    cfg = cfg.model_copy(update={"data": cfg.data.model_copy(update={"path": stored_path(data_path)})})
    cfg = fill_policy_from_dataset(cfg, ds, run)
    train_eps, val_eps = run_split(cfg, len(ds))
    seed_everything(cfg.train.seed)  # before the weights are drawn: fresh runs with one seed start alike
    policy = build_policy(cfg)  # before the sets: encoding codes draws from the global RNG
    if wds:  # the samples (and their latent codes) were fixed at export: check they are this run's
        check_spec(ds.index, policy_spec(cfg, run), str(data_path))
        train_set, val_set = policy_streams(cfg, ds)
    else:
        train_set, val_set = policy_sets(cfg, ds, run, cfg.options.augment, (train_eps, val_eps))
    if run is not None:
        policy.set_codebook(run.model.nsvq.codebook)
        if dist.is_main():
            copy_latent_run(run, out / POLICY_LATENT_DIR)
        dist.barrier()
        del run
    log(
        f"policy: {len(train_set)} training samples from {len(train_eps)} episodes, "
        f"{0 if val_set is None else len(val_set)} validation samples; conditioned on {cfg.model.conditioning}"
        + (f" (latents from {cfg.options.latents})" if cfg.model.reads_latents else "")
    )

    def loss_fn(batch: dict, step: int):
        return policy.loss(batch)

    trainer = Trainer({"policy": policy}, loss_fn, train_set, cfg, out, val_set=val_set, resume=resume)
    result = trainer.fit()
    return {"step": result.step, "train": result.last_train, "val": result.last_val}
