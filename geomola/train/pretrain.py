"""`geomola pretrain`: stage `vae` (RGB VAE, then the pointmap VAE initialised from it) and stage
`latents` (the motion-latent model over the frozen VAEs), on the shared Trainer.

The run folder's layout is `geomola.runs.layout`'s; its config is `geomola.runs.PretrainConfig`.
Several converted datasets (`--data A --data B`: more demos, or videos the policy never gets) are
read as one `geomola.data.union.DatasetUnion`: the VAEs and the latent model train on the windows
of all of them, pointmaps are normalised by the scene box over all of them, and each dataset is
split into train and held-out episodes on its own (`geomola.runs.samples.pretrain_split`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch.utils.data import Dataset

from geomola.data.dataset import Dataset as ConvertedDataset
from geomola.data.union import DatasetUnion, open_datasets
from geomola.data.wds_meta import ExportedDataset, open_export
from geomola.data.wds_shards import is_webdataset_path
from geomola.data.windows import FrameWindowDataset, collate_windows
from geomola.errors import ConfigError, InputError
from geomola.models.latent_model import LatentModel, WindowBatch
from geomola.models.motion_pixels import MOVING_THRESHOLD_M
from geomola.models.pointmap_coding import FrameGeometry, lowpass_channels, pointmap_coding
from geomola.models.pretrain_presets import LatentModelConfig, check_latent_config
from geomola.models.vae import (
    KLAutoencoder,
    PointmapNormalizer,
    build_vae,
    calibrate_latent_stats,
    check_lowpass,
    init_pointmap_vae_from_rgb,
    input_to_rgb,
    load_diffusers_vae,
    psnr,
    save_vae,
)
from geomola.models.vae_augment import AugmentRanges, augment_frames
from geomola.runs.config import CONFIG_NAME, OptimConfig, TrainConfig, load_run_config
from geomola.runs.latent_run import load_latent_model, load_vaes, vae_folder
from geomola.runs.layout import CACHE_DIR, LATENT_DIR, VAE_DIR, resolve_saved_path, stored_path
from geomola.runs.pretrain_config import PretrainConfig, PretrainOptions
from geomola.runs.sample_spec import check_spec, pretrain_spec
from geomola.runs.samples import PretrainData, fill_pretrain_from_dataset, frame_windows, pretrain_sets, pretrain_split
from geomola.train import distributed as dist
from geomola.train import future_figures
from geomola.train.loop import Trainer
from geomola.train.wds_sets import pretrain_streams

STAGES = ("all", "vae", "latents")


# ----------------------------------------------------------------------------- dataset plumbing
class CurrentFrames:
    """The VAEs' view of window batches: each window's current frame (the last past one) as VAE input,
    and its true points, coded as the model config says (`model.pointmap_input`)."""

    def __init__(self, m: LatentModelConfig):
        self.m = m
        self.coding = pointmap_coding(m)
        self.normalizer = PointmapNormalizer(m.bounds_lo, m.bounds_hi)

    def view(self, batch: dict) -> WindowBatch:
        """The batch cut to each window's current frame, in model layout (one frame: cheap to build)."""
        w = int(batch["rgb_past"].shape[1])
        one = {k: v for k, v in batch.items() if not k.endswith(("_past", "_future"))}
        for key, value in batch.items():
            if key.endswith("_past"):  # the current frame stands in for the future too: only its pixels are used
                now = torch.as_tensor(value)[:, w - 1 : w]
                one[key], one[key[: -len("_past")] + "_future"] = now, now
        return WindowBatch.from_batch(one, 1, tuple(self.m.image_size), self.normalizer)

    def inputs(self, batch: dict, kind: str) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(N, 3, H, W) VAE inputs of the batch's current frames (N = windows x views) of `kind` ("rgb"
        or "pointmap"), and for pointmaps their valid masks (N, 1, H, W)."""
        return self.inputs_of(self.view(batch), kind)

    def inputs_of(self, view: WindowBatch, kind: str) -> tuple[torch.Tensor, torch.Tensor | None]:
        """`inputs` of a batch already cut by `view` (several kinds from one cut)."""
        now = slice(0, 1)
        if kind != "pointmap":
            return view.rgb[:, :, now].flatten(0, 2), None
        return self.coding.encode(view.geometry(now)).flatten(0, 2), view.valid[:, :, now].flatten(0, 2)

    def truth(self, view: WindowBatch) -> FrameGeometry:
        """The current frames' points (N, H, W, 3), NaN invalid, with their rays where read, of a `view`."""
        return view.geometry(slice(0, 1)).flatten(0, 2)


def _subset(n: int, k: int) -> list[int]:
    """k indices spread evenly over range(n) (all when n <= k)."""
    return list(range(n)) if n <= k else [int(i) for i in np.linspace(0, n - 1, k).round()]


def _batches(dataset: Dataset, indices: Sequence[int], size: int):
    """Collated batches of dataset items at `indices`."""
    for i in range(0, len(indices), size):
        yield collate_windows([dataset[j] for j in indices[i : i + size]])


# ----------------------------------------------------------------------------- stage vae
def _stage_cfg(cfg: PretrainConfig, optim: OptimConfig, train: TrainConfig) -> PretrainConfig:
    """The run config with one stage's loop settings as its optim/train sections."""
    return cfg.model_copy(update={"optim": optim, "train": train})


def _train_vae(
    vae: KLAutoencoder,
    kind: str,
    frames: Dataset,
    val: Dataset | None,
    cfg: PretrainConfig,
    run_dir: Path,
    resume: bool,
    steps: int | None = None,
) -> None:
    """Fit one VAE on the current frames of `frames` with the masked reconstruction loss."""
    train = cfg.vae_train if steps is None else cfg.vae_train.model_copy(update={"steps": steps, "epochs": None})

    augment = cfg.options.vae_augment
    m = cfg.latent_config()
    current = CurrentFrames(m)
    # a range input repeats one value on its 3 channels: no turn, and one shift for all three (the scene
    # nearer or farther along the rays: held-out RLBench frames decode shifted by their distance)
    ranges = AugmentRanges(value_yaw_deg=0.0, shared_shift=True) if m.pointmap_input == "range" else AugmentRanges()

    def loss_fn(batch: dict, step: int):
        x, valid = current.inputs(batch, kind)
        if augment and vae.training:  # validation losses stay on the frames as they are
            x, valid = augment_frames(x, valid, ranges)
        return vae.reconstruction_loss(x, valid)

    Trainer(
        {"vae": vae},
        loss_fn,
        frames,
        _stage_cfg(cfg, cfg.vae_optim, train),
        run_dir,
        val_set=val,
        collate_fn=collate_windows,
        resume=resume,
    ).fit()


@torch.no_grad()
def vae_metrics(
    vae: KLAutoencoder, kind: str, frames: Dataset, m: LatentModelConfig, n: int = 256, batch: int = 16
) -> dict[str, float]:
    """Reconstruction quality on up to n frames: pointmap error in mm over valid pixels (the points the
    decode rebuilds against the frame's own), or RGB PSNR."""
    vae.eval()
    dev = next(vae.parameters()).device
    current = CurrentFrames(m)
    errs, scores = [], []
    for b in _batches(frames, _subset(len(frames), n), batch):
        view = current.view(b)
        x, valid = current.inputs_of(view, kind)
        x = x.to(dev)
        rec = vae.reconstruct(x, None if valid is None else valid.to(dev))
        if kind == "pointmap":
            truth = current.truth(view).to(dev)
            v = valid[:, 0].to(dev)
            d = (current.coding.decode(rec, truth) - truth.metres)[v].norm(dim=-1) * 1000.0
            errs.append(d.cpu())
        else:
            scores.append((psnr(input_to_rgb(rec), input_to_rgb(x)), x.shape[0]))
    if kind == "pointmap":
        e = torch.cat(errs)
        return {
            "median_mm": float(e.median()),
            "p90_mm": float(torch.quantile(e[:2_000_000], 0.9)),
            "mean_mm": float(e.mean()),
        }
    return {"psnr": sum(s * k for s, k in scores) / sum(k for _, k in scores)}


def _calibrate(vae: KLAutoencoder, kind: str, frames: Dataset, m: LatentModelConfig, n: int, dev: torch.device) -> None:
    """Measure the latent shift/scale of a trained VAE on up to n frames."""
    vae.eval()
    current = CurrentFrames(m)
    data = (
        (x.to(dev), None if v is None else v.to(dev))
        for x, v in (current.inputs(b, kind) for b in _batches(frames, _subset(len(frames), n), 16))
    )
    calibrate_latent_stats(vae, data)


def run_vae_stage(
    cfg: PretrainConfig,
    ds: PretrainData,
    out: Path,
    train_eps: list[int],
    val_eps: list[int],
    resume: bool = False,
    log: Callable[[str], None] = print,
) -> dict:
    """Train (or load) the RGB VAE, initialise the pointmap VAE from it and fine-tune it; report errors."""
    m = cfg.latent_config()
    if isinstance(ds, ExportedDataset):  # webdataset export: stream its windows, evaluate on a few in memory
        frames_train, frames, val = pretrain_streams(ds, cfg.vae_train, cfg.options.calib_frames)
    else:
        frames_train = frames = frame_windows(ds, train_eps, m, 1, 1, current_only=True)  # all the VAEs see
        val = frame_windows(ds, val_eps, m, 1, 1, current_only=True) if val_eps else None
    dev = dist.resolve_device(cfg.vae_train.device)
    final = {k: out / VAE_DIR / k for k in ("rgb", "pointmap")}
    opts = cfg.options

    if (final["rgb"] / "config.json").is_file():
        rgb = load_diffusers_vae(final["rgb"], m.vae)
        log(f"RGB VAE: reusing {final['rgb']}")
    else:
        if opts.init_vae:
            rgb = load_diffusers_vae(opts.init_vae, m.vae)
            log(f"RGB VAE: starting from {opts.init_vae}")
        else:
            torch.manual_seed(cfg.train.seed)
            rgb = build_vae(m.vae, m.image_size[0])
        rgb_steps = opts.rgb_vae_steps if opts.rgb_vae_steps is not None else (0 if opts.init_vae else None)
        if rgb_steps != 0:
            _train_vae(rgb, "rgb", frames_train, val, cfg, out / "vae_rgb", resume, rgb_steps)
        rgb.to(dev)
        _calibrate(rgb, "rgb", frames, m, opts.calib_frames, dev)
        if dist.is_main():
            save_vae(rgb, final["rgb"])
        dist.barrier()

    if (final["pointmap"] / "config.json").is_file():
        pm = check_lowpass(load_diffusers_vae(final["pointmap"], m.vae), lowpass_channels(m), final["pointmap"])
        log(f"pointmap VAE: reusing {final['pointmap']}")
    else:
        pm = init_pointmap_vae_from_rgb(rgb, lowpass_channels(m))
        _train_vae(pm, "pointmap", frames_train, val, cfg, out / "vae_pointmap", resume)
        pm.to(dev)
        _calibrate(pm, "pointmap", frames, m, opts.calib_frames, dev)
        if dist.is_main():
            save_vae(pm, final["pointmap"])
        dist.barrier()

    rgb.to(dev), pm.to(dev)
    report = {
        "pointmap": {"train": vae_metrics(pm, "pointmap", frames, m)},
        "rgb": {"train": vae_metrics(rgb, "rgb", frames, m)},
    }
    if val is not None:
        report["pointmap"]["val"] = vae_metrics(pm, "pointmap", val, m)
        report["rgb"]["val"] = vae_metrics(rgb, "rgb", val, m)
    if dist.is_main():
        (out / VAE_DIR / "metrics.json").write_text(json.dumps(report, indent=2))
    for split, r in report["pointmap"].items():
        log(f"pointmap VAE ({split}): median {r['median_mm']:.1f} mm, p90 {r['p90_mm']:.1f} mm")
    for split, r in report["rgb"].items():
        log(f"RGB VAE ({split}): PSNR {r['psnr']:.2f} dB")
    return report


# ----------------------------------------------------------------------------- latent cache
class CachedLatentWindows(Dataset):
    """A FrameWindowDataset whose items also carry cached VAE latents "latent_<branch>_past/_future".

    current_only: the items' pixels are the current frame's alone (`FrameWindowDataset.item`), all the
    latent model's training loss reads besides the latents; evaluation needs the true future's pixels.
    """

    def __init__(
        self,
        windows: FrameWindowDataset,
        cache: dict[str, np.ndarray],
        starts: dict[int, int],
        current_only: bool = False,
    ):
        self.windows, self.cache, self.starts, self.current_only = windows, cache, starts, current_only

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = self.windows.item(index, self.current_only)
        ep = int(item["episode"])
        past, future, _, _ = self.windows.frame_indices(ep, int(item["frame"]))
        base = self.starts[ep]
        for branch, arr in self.cache.items():
            item[f"latent_{branch}_past"] = torch.from_numpy(np.asarray(arr[base + past], np.float32))
            item[f"latent_{branch}_future"] = torch.from_numpy(np.asarray(arr[base + future], np.float32))
        return item


@torch.no_grad()
def build_latent_cache(
    model: LatentModel, ds: ConvertedDataset | DatasetUnion, out: Path, log: Callable[[str], None] = print
) -> tuple[dict, dict]:
    """Encode every frame of every episode once per branch into RUN/latent_cache/<branch>.npy (float16);
    a cache of another frame count (other datasets) is encoded again."""
    folder = out / CACHE_DIR
    m = model.cfg
    starts, total = {}, 0
    for i, rec in enumerate(ds.episodes):
        starts[i] = total
        total += rec.length
    meta_path = folder / "index.json"
    cached = json.loads(meta_path.read_text()).get("frames") if meta_path.is_file() else None
    if dist.is_main() and cached != total:
        folder.mkdir(parents=True, exist_ok=True)
        frames = frame_windows(ds, list(range(len(ds))), m, 1, 1, current_only=True)
        arrays = {}
        for branch in model.branches:
            vae = model.vaes[branch]
            c, f = vae.latent_channels, vae.downsample
            shape = (total, model.n_views, c, m.image_size[0] // f, m.image_size[1] // f)
            arrays[branch] = np.lib.format.open_memmap(folder / f".{branch}.npy.tmp", "w+", np.float16, shape)
        pos, current = 0, CurrentFrames(m)
        for b in _batches(frames, list(range(len(frames))), 16):
            view = current.view(b)  # cut once, read by every branch
            for branch, arr in arrays.items():
                x, valid = current.inputs_of(view, branch)  # (B*V, 3, H, W)
                dev = next(model.vaes[branch].parameters()).device
                z = model.vaes[branch].encode(x.to(dev), None if valid is None else valid.to(dev))
                arr[pos : pos + z.shape[0] // model.n_views] = z.reshape(-1, model.n_views, *z.shape[1:]).cpu().numpy()
            pos += b["rgb_past"].shape[0]
        for branch, arr in arrays.items():
            arr.flush()
            del arr
            (folder / f".{branch}.npy.tmp").replace(folder / f"{branch}.npy")
        meta_path.write_text(json.dumps({"frames": total, "branches": list(arrays)}))
        log(f"cached latents of {total} frames in {folder}")
    dist.barrier()
    cache = {b: np.load(folder / f"{b}.npy", mmap_mode="r") for b in model.branches}
    return cache, starts


# ----------------------------------------------------------------------------- stage latents
@torch.no_grad()
def future_metrics(
    model: LatentModel,
    windows: Dataset,
    n: int,
    batch: int,
    steps: int | None,
    seed: int = 0,
    moving_threshold_m: float = MOVING_THRESHOLD_M,
) -> dict[str, float]:
    """evaluate_future averaged over up to n windows (weighted by batch size, per figure over the
    batches where it is defined: a batch without moving pixels has no moving-pixel figures)."""
    model.eval()
    dev = model.nsvq.codebook.device
    sums: dict[str, float] = {}
    weights: dict[str, int] = {}
    g = torch.Generator(device=dev).manual_seed(seed)
    for b in _batches(windows, _subset(len(windows), n), batch):
        res = model.evaluate_future(b, steps=steps, generator=g, moving_threshold_m=moving_threshold_m)
        k = len(b["frame"])
        for key, v in res.items():
            weights.setdefault(key, 0)
            if np.isfinite(v):
                sums[key] = sums.get(key, 0.0) + v * k
                weights[key] += k
    out = {key: sums[key] / k if k else float("nan") for key, k in weights.items()}
    if "moving_threshold_m" in out:  # a setting, not an average
        out["moving_threshold_m"] = float(moving_threshold_m)
    return out


def run_latent_stage(
    cfg: PretrainConfig,
    ds: PretrainData,
    out: Path,
    train_eps: list[int],
    val_eps: list[int],
    resume: bool = False,
    log: Callable[[str], None] = print,
) -> dict:
    """Train the motion-latent model over the frozen VAEs; evaluate future prediction afterwards."""
    m = cfg.latent_config()
    torch.manual_seed(cfg.train.seed)
    opts = cfg.options
    model = LatentModel.from_config(m, load_vaes(vae_folder(out, cfg), m))
    if isinstance(ds, ExportedDataset):  # webdataset export: stream its windows, evaluate on a few in memory
        if opts.cache_latents:
            log("latent cache: needs the converted dataset; streaming the export's windows without it")
        train_set, train_eval, val_set = pretrain_streams(ds, cfg.train, opts.eval_windows)
    else:
        train_set, val_set = pretrain_sets(cfg, ds, (train_eps, val_eps))
        train_eval = train_set
    if opts.cache_latents and not isinstance(ds, ExportedDataset):
        model.to(dist.resolve_device(cfg.train.device))
        cache, starts = build_latent_cache(model, ds, out, log)
        train_eval = CachedLatentWindows(train_set, cache, starts)
        train_set = CachedLatentWindows(train_set, cache, starts, current_only=True)
        val_set = CachedLatentWindows(val_set, cache, starts) if val_set is not None else None

    def loss_fn(batch: dict, step: int):
        return model.loss(batch)

    def on_step_end(step: int, outputs: dict) -> None:
        model.on_train_step_end(step)

    def val_fn(step: int) -> dict[str, float]:
        res = future_metrics(
            model,
            val_set,
            opts.eval_windows,
            opts.eval_batch,
            opts.eval_steps,
            moving_threshold_m=opts.moving_threshold_m,
        )
        losses = [
            model.loss(b)[1] for b in _batches(val_set, _subset(len(val_set), opts.eval_windows), opts.eval_batch)
        ]
        res.update({k: float(np.mean([x[k] for x in losses])) for k in losses[0] if k.startswith("loss")})
        return res

    result = Trainer(
        {"latent_model": model},
        loss_fn,
        train_set,
        cfg,
        out / LATENT_DIR,
        collate_fn=collate_windows,
        val_fn=val_fn if val_set is not None else None,
        hooks=[on_step_end],
        resume=resume,
    ).fit()
    report = {
        "train": future_metrics(
            model,
            train_eval,
            opts.eval_windows,
            opts.eval_batch,
            opts.eval_steps,
            moving_threshold_m=opts.moving_threshold_m,
        )
    }
    if val_set is not None:  # the Trainer validated at the last step already
        report["val"] = {k: v for k, v in result.last_val.items() if k not in ("split", "step", "epoch")}
    report["codebook"] = model.nsvq.metrics()
    if dist.is_main():
        (out / LATENT_DIR / "eval.json").write_text(json.dumps(report, indent=2))
    log_future(report, model.nsvq.num_codes, log)
    return report


def _beside_copy_last(r: dict, key: str) -> str:
    """`key`'s figure beside copy-last's, raw and through the VAE: "24.9 mm vs copy-last 37.6, through the VAE 44.8"."""
    return f"{r[key]:.1f} mm vs copy-last {r[f'copy_last_{key}']:.1f}, through the VAE {r[f'copy_last_vae_{key}']:.1f}"


def log_future(report: dict, num_codes: int, log: Callable[[str], None]) -> None:
    """Per split: future pointmaps over all and over moving pixels beside copying the last frame
    (raw and through the pointmap VAE), RGB beside copy-last; then the codebook."""
    for split in [k for k in report if k != "codebook"]:
        r = report[split]
        if r and "pm_l1_mm" in r:
            log(
                f"future pointmaps ({split}): L1 {_beside_copy_last(r, 'pm_l1_mm')}; "
                f"Chamfer {_beside_copy_last(r, 'chamfer_mm')}"
            )
            log(
                f"  moving pixels ({100 * r['moving_fraction']:.1f} % move > {1000 * r['moving_threshold_m']:g} mm): "
                f"L1 {_beside_copy_last(r, 'pm_l1_moving_mm')}; Chamfer {_beside_copy_last(r, 'chamfer_moving_mm')}"
            )
            log(f"  static pixels: L1 {_beside_copy_last(r, 'pm_l1_static_mm')}")
            if "latent_change_ratio" in r:
                log(f"  predicted latent change: {r['latent_change_ratio']:.2f} of the true change (0 = copy-last)")
        if r and "rgb_psnr" in r:
            log(f"future RGB ({split}): PSNR {r['rgb_psnr']:.2f} dB vs copy-last {r['copy_last_rgb_psnr']:.2f}")
    cb = report["codebook"]
    used = round(cb["run_utilisation"] * num_codes)
    log(f"codebook: {used} of {num_codes} codes used over the run, perplexity {cb['run_perplexity']:.2f}")


def evaluate_pretrain(
    run: str | Path,
    log: Callable[[str], None] = print,
    moving_threshold_m: float | None = None,
    write: bool = True,
    decode: str | None = None,
    data: Sequence[str | Path] | None = None,
    windows: int | None = None,
) -> dict:
    """`geomola pretrain --eval RUN`: future prediction on the run's train and held-out windows again.

    moving_threshold_m overrides the run's `options.moving_threshold_m`, decode its
    `model.diffusion.decode` (how sampled latents become frames); with write=False nothing is
    written into the run (no eval.json, no pictures), only logged and returned. `data` (`--eval RUN
    --data OTHER`): evaluate on every episode of other converted datasets instead (split "other"),
    with the run's windows and normalisation box; nothing is written. `windows` overrides the
    run's `options.eval_windows` (windows per split).
    """
    if moving_threshold_m is not None and not moving_threshold_m > 0:
        raise ConfigError(f"the moving-pixel threshold must be > 0 metres, got {moving_threshold_m}")
    run = Path(run)
    cfg = load_run_config(run / LATENT_DIR)
    if not isinstance(cfg, PretrainConfig):
        raise InputError(run, f"is a {cfg.kind!r} run, not a pretrain run")
    model = load_latent_model(run)
    if decode is not None:
        model.cfg.diffusion = dataclasses.replace(model.cfg.diffusion, decode=decode)
        check_latent_config(model.cfg)
    if data:
        ds = open_datasets(list(data))
        train_eps, val_eps = list(range(len(ds))), []
        splits = (("other", train_eps),)
    else:
        ds = open_datasets([resolve_saved_path(p, run) for p in cfg.data.all_paths()])
        train_eps, val_eps = pretrain_split(cfg, ds)
        splits = (("train", train_eps), ("val", val_eps))
    write = write and not data
    m, opts = cfg.latent_config(), cfg.options
    if windows is not None:
        if windows < 1:
            raise ConfigError(f"the evaluation needs at least one window per split, got {windows}")
        opts = opts.model_copy(update={"eval_windows": int(windows)})
    threshold = opts.moving_threshold_m if moving_threshold_m is None else moving_threshold_m
    report = {}
    for split, eps in splits:
        if eps:
            report[split] = future_metrics(
                model,
                frame_windows(ds, eps, m, m.window, opts.stride, opts.future),
                opts.eval_windows,
                opts.eval_batch,
                opts.eval_steps,
                moving_threshold_m=threshold,
            )
    report["codebook"] = model.nsvq.metrics()
    if write:
        (run / LATENT_DIR / "eval.json").write_text(json.dumps(report, indent=2))
    log_future(report, model.nsvq.num_codes, log)
    if write:
        future_figures.write_future_figures(
            model,
            frame_windows(ds, val_eps or train_eps, m, m.window, opts.stride, opts.future),
            run / LATENT_DIR / future_figures.FUTURES_DIR,
            steps=opts.eval_steps,
            split="val" if val_eps else "train",
            log=log,
        )
    return report


# ----------------------------------------------------------------------------- entry point
def _stored_options(opts: PretrainOptions) -> PretrainOptions:
    """The options with their folder paths resolved, as the run's config stores them."""
    return opts.model_copy(update={"init_vae": stored_path(opts.init_vae), "vae_run": stored_path(opts.vae_run)})


def open_pretrain_data(data_paths: Sequence[str | Path]) -> PretrainData:
    """The dataset(s) of a pretraining run: one converted dataset or webdataset export, or the union of
    several converted datasets (an export cannot be one of several)."""
    paths = [str(p) for p in data_paths]
    exports = [p for p in paths if is_webdataset_path(p)]
    if exports and len(paths) > 1:
        raise ConfigError(
            f"{exports[0]}: a webdataset export cannot be one of several --data (give converted datasets)"
        )
    return open_export(paths[0]) if exports else open_datasets(paths)


def log_datasets(ds: PretrainData, val_eps: list[int], log: Callable[[str], None]) -> None:
    """One line per dataset of a union: its episodes and how many are held out."""
    if not isinstance(ds, DatasetUnion):
        return
    held = set(val_eps)
    log(f"pretraining on {len(ds.parts)} datasets, {len(ds)} episodes:")
    for part, start in zip(ds.parts, ds.offsets):
        n_val = sum(1 for e in range(int(start), int(start) + len(part)) if e in held)
        log(f"  {part.path}: {len(part)} episodes, {n_val} held out")


def run_pretrain(
    cfg: PretrainConfig,
    data_path: str | Path | Sequence[str | Path],
    out: str | Path,
    stage: Literal["all", "vae", "latents"] = "all",
    resume: bool = False,
    log: Callable[[str], None] = print,
) -> dict:
    """Run the pretraining stage(s) on the dataset(s) at data_path into the run folder out.

    Several paths: the union of those converted datasets; config.yaml records them as `data.path`
    (the first) and `data.more_paths`.
    """
    if stage not in STAGES:
        raise ConfigError(f"stage must be one of {STAGES}, got {stage!r}")
    out = Path(out)
    paths = [data_path] if isinstance(data_path, (str, Path)) else list(data_path)
    if not paths:
        raise ConfigError("pretraining needs at least one dataset")
    dist.init_distributed(cfg.train.device)
    ds = open_pretrain_data(paths)
    saved = out / CONFIG_NAME
    if saved.is_file() and stage != "latents" and not resume and (out / VAE_DIR).exists():
        raise ConfigError(f"{out}: already holds a pretraining run; pass --resume or choose a new folder")
    stored = [stored_path(p) for p in paths]
    cfg = fill_pretrain_from_dataset(
        cfg.model_copy(
            update={
                "data": cfg.data.model_copy(update={"path": stored[0], "more_paths": stored[1:]}),
                "options": _stored_options(cfg.options),
            }
        ),
        ds,
    )
    train_eps, val_eps = pretrain_split(cfg, ds)  # before anything is written: a split may be refused
    if dist.is_main():
        out.mkdir(parents=True, exist_ok=True)
        cfg.save(saved)
    log_datasets(ds, val_eps, log)
    if isinstance(ds, ExportedDataset):  # the export fixed windows and split: check they are this run's
        check_spec(ds.index, pretrain_spec(cfg), str(paths[0]))
    report: dict[str, Any] = {}
    if stage in ("all", "vae"):
        report["vae"] = run_vae_stage(cfg, ds, out, train_eps, val_eps, resume, log)
    if stage in ("all", "latents"):
        report["latents"] = run_latent_stage(cfg, ds, out, train_eps, val_eps, resume, log)
    return report
