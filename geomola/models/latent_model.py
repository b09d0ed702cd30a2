"""Stage 2 of pretraining: the motion-latent model (encoder phi + NSVQ + future-prediction branches).

loss = L_pm + L_rgb + L_vq (paper Sec. 3.2): phi encodes the current frame o^t (last past frame)
and the instruction into n_s vectors, NSVQ quantises them, and each enabled branch denoises the
next w VAE latents given the last w and the quantised vectors. The VAEs are frozen submodules
(their latents can come cached in the batch instead). A branch switched off by `branches` has no
VAE, no denoiser and no loss term.

The batch layout this module reads is fixed in `WindowBatch.from_batch` (one place to align with
geomola/data/windows.py).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import torch
import torch.nn as nn

from geomola.data.windows import CURRENT_ONLY
from geomola.errors import InputError
from geomola.models.future_diffusion import FutureBranch
from geomola.models.motion_encoder import MotionEncoder
from geomola.models.motion_pixels import MOVING_THRESHOLD_M, MotionMasks, pixel_errors
from geomola.models.nsvq import NSVQ
from geomola.models.pointmap_coding import FrameGeometry, lowpass_channels, pointmap_coding
from geomola.models.pretrain_presets import LatentModelConfig, check_branches
from geomola.models.text import build_text_encoder
from geomola.models.vae import (
    KLAutoencoder,
    PointmapNormalizer,
    build_vae,
    chamfer_mm,
    input_to_pointmap,
    input_to_rgb,
    psnr,
)

COMPOSITE_RGB_CHANGE = 0.1  # decode "composite": an RGB pixel counts as changing above this (of 1) in a channel


# ----------------------------------------------------------------------------- batch contract
@dataclass
class WindowBatch:
    """One batch of frame windows in model layout; T = 2w frames t-w+1 .. t+w, V views.

    rgb (B, V, T, 3, H, W) in [-1, 1]; pointmap (B, V, T, 3, H, W) normalised, 0 where invalid;
    valid (B, V, T, 1, H, W) bool; metres (B, V, T, H, W, 3) with NaN invalid; rays (B, V, T, H, W, 3)
    unit world directions, origin (B, V, T, 3) camera centres and ranges (B, V, T, H, W) the points'
    distances from them (unclipped), or None (the batch has none); latents: cached
    standardised VAE latents per branch (B, V, T, C, h, w); frame_mask (B, T) (False = an edge
    repeat); instructions: list of strings; lang: (B, D) stored sentence embeddings or None.
    """

    rgb: torch.Tensor
    pointmap: torch.Tensor
    valid: torch.Tensor
    metres: torch.Tensor
    rays: torch.Tensor | None
    origin: torch.Tensor | None
    ranges: torch.Tensor | None
    latents: dict[str, torch.Tensor]
    frame_mask: torch.Tensor | None
    instructions: list[str] | None
    lang: torch.Tensor | None
    current_only: bool = False  # every frame's pixels are the current frame's (cached-latent training windows)

    @staticmethod
    def from_batch(
        batch: Mapping[str, Any],
        window: int,
        image_size: tuple[int, int],
        norm: PointmapNormalizer,
        device: torch.device | None = None,
    ) -> WindowBatch:
        """Read a collated `geomola.data.windows.FrameWindowDataset` batch.

        Keys (w = window; a camera axis V after w when the dataset was given a camera list):
        "rgb_past"/"rgb_future" (B, w, [V,] 3, H, W) in [-1, 1]; "pointmap_past"/"pointmap_future"
        (B, w, [V,] 3, H, W) normalised by the scene bounds, 0 invalid; "valid_past"/"valid_future"
        (B, w, [V,] 1, H, W); optional "pad_past"/"pad_future" (B, w) (True = real frame),
        "instruction" (B strings), "lang_embedding" (B, D) (D = 0: none stored), optional
        "rays_past"/"_future" (B, w, [V,] 3, H, W), "origin_past"/"_future" (B, w, [V,] 3, 1, 1) and
        "range_past"/"_future" (B, w, [V,] 1, H, W), and cached
        latents "latent_pointmap_past"/"_future", "latent_rgb_past"/"_future" (B, w, [V,] C, h, w).
        """

        def get(key: str, required: bool = True) -> torch.Tensor | None:
            """batch[key] as (B, V, w, C, H, W) (a missing camera axis becomes V = 1)."""
            if key not in batch:
                if required:
                    raise InputError(None, f"frame-window batch has no {key!r} (keys: {sorted(batch)})")
                return None
            x = torch.as_tensor(batch[key])
            x = x.to(device) if device is not None else x
            if x.ndim == 5:  # no camera axis: one view
                x = x.unsqueeze(2)
            if x.ndim != 6 or x.shape[1] != window:
                raise InputError(None, f"batch[{key!r}] must be (B, {window}, [V,] C, H, W), got {tuple(x.shape)}")
            return x.transpose(1, 2)  # (B, V, w, C, H, W)

        def pair(name: str, required: bool = True) -> torch.Tensor | None:
            """Past and future of `name` joined along time: (B, V, 2w, C, H, W)."""
            past, future = get(f"{name}_past", required), get(f"{name}_future", required)
            return None if past is None else torch.cat([past, future], dim=2)

        rgb, pm, valid = pair("rgb").float(), pair("pointmap").float(), pair("valid").bool()
        if tuple(rgb.shape[-2:]) != tuple(image_size) or tuple(pm.shape[-2:]) != tuple(image_size):
            raise InputError(
                None,
                f"frames are {tuple(rgb.shape[-2:])}, the model expects {tuple(image_size)}: "
                "build the FrameWindowDataset with image_size set to the model's",
            )
        metres = input_to_pointmap(pm, norm)
        metres = torch.where(valid.movedim(-3, -1), metres, torch.full_like(metres, float("nan")))
        latents = {b: lat.float() for b in ("pointmap", "rgb") if (lat := pair(f"latent_{b}", False)) is not None}
        rays, origin, ranges = pair("rays", False), pair("origin", False), pair("range", False)
        fm = None
        if "pad_past" in batch and "pad_future" in batch:
            fm = torch.cat([torch.as_tensor(batch["pad_past"]), torch.as_tensor(batch["pad_future"])], 1)
            fm = fm.bool().to(rgb.device)
        instr = batch.get("instruction")
        lang = batch.get("lang_embedding")
        if lang is not None:
            lang = torch.as_tensor(lang).float().to(rgb.device)
            lang = lang if lang.ndim == 2 and lang.shape[1] > 0 else None
        return WindowBatch(
            rgb=rgb,
            pointmap=pm * valid,
            valid=valid,
            metres=metres,
            rays=None if rays is None else rays.float().movedim(-3, -1),
            origin=None if origin is None else origin.float()[..., 0, 0],
            ranges=None if ranges is None else ranges.float()[..., 0, :, :],
            latents=latents,
            frame_mask=fm,
            instructions=None if instr is None else [str(x) for x in instr],
            lang=lang,
            current_only=bool(torch.as_tensor(batch.get(CURRENT_ONLY, False)).any()),
        )

    def geometry(self, frames: slice = slice(None)) -> FrameGeometry:
        """Points (B, V, T', H, W, 3) of the frames `frames`, with their rays where the batch has them."""

        def cut(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t[:, :, frames]

        return FrameGeometry(self.metres[:, :, frames], cut(self.rays), cut(self.origin), cut(self.ranges))


# ----------------------------------------------------------------------------- the model
class LatentModel(nn.Module):
    """phi + NSVQ + one FutureBranch per enabled modality, over frozen VAEs."""

    def __init__(self, cfg: LatentModelConfig, vaes: Mapping[str, KLAutoencoder]):
        super().__init__()
        cfg = replace(cfg, branches=check_branches(cfg.branches))
        missing = [b for b in cfg.branches if b not in vaes]
        if missing:
            raise ValueError(f"LatentModel needs a VAE for branches {missing}")
        self.cfg = cfg
        self.normalizer = PointmapNormalizer(cfg.bounds_lo, cfg.bounds_hi)
        self.coding = pointmap_coding(cfg)  # what the pointmap VAE encodes: world xyz or range along the rays
        self.text = build_text_encoder(cfg.text)
        cb = cfg.codebook
        self.n_views = len(cfg.cameras) or 1  # no cameras named: the dataset's first one
        self.encoder = MotionEncoder(
            cfg.encoder, cfg.image_size, self.n_views, cb.code_dim, cfg.text.dim if self.text is not None else None
        )
        self.nsvq = NSVQ(cb.num_codes, cb.code_dim, cb.beta, cb.replace_schedule)
        self.vaes = nn.ModuleDict({b: vaes[b] for b in cfg.branches})
        self.vaes.requires_grad_(False)
        self.branches = nn.ModuleDict()
        for b in cfg.branches:
            vae = self.vaes[b]
            lat = (cfg.image_size[0] // vae.downsample, cfg.image_size[1] // vae.downsample)
            self.branches[b] = FutureBranch(
                cfg.diffusion, vae.latent_channels, lat, cfg.window, self.n_views, cb.code_dim, cfg.encoder.n_queries
            )
        self.vaes.eval()

    @classmethod
    def from_config(cls, cfg: LatentModelConfig, vaes: Mapping[str, KLAutoencoder] | None = None) -> LatentModel:
        """Build from a config; VAEs default to fresh ones of shape cfg.vae (load weights after)."""
        if vaes is None:
            vaes = {
                b: build_vae(cfg.vae, cfg.image_size[0], lowpass_channels(cfg, b)) for b in check_branches(cfg.branches)
            }
        return cls(cfg, vaes)

    def train(self, mode: bool = True) -> LatentModel:
        """Train mode for everything but the frozen VAEs."""
        super().train(mode)
        self.vaes.eval()
        return self

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Parameters the optimiser updates (everything but the frozen VAEs and CLIP)."""
        return [p for p in self.parameters() if p.requires_grad]

    # --------------------------------------------------------------- pieces
    def window_batch(self, batch: Mapping[str, Any]) -> WindowBatch:
        """The batch in model layout on this model's device."""
        dev = self.nsvq.codebook.device
        wb = WindowBatch.from_batch(batch, self.cfg.window, self.cfg.image_size, self.normalizer, dev)
        if wb.rgb.shape[1] != self.n_views:
            raise InputError(
                None,
                f"batch has {wb.rgb.shape[1]} camera view(s), the model was built for "
                f"{self.n_views} ({list(self.cfg.cameras)})",
            )
        return wb

    def _text(self, wb: WindowBatch) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Instruction tokens and padding mask for the encoder (None when text is off)."""
        if self.text is None:
            return None, None
        if self.cfg.text.kind == "stored":
            if wb.lang is None:
                raise InputError(None, "text encoder 'stored' needs batch['lang_embedding']")
            return self.text(wb.lang)
        if wb.instructions is None:
            raise InputError(None, f"text encoder {self.cfg.text.kind!r} needs batch['instruction']")
        return self.text(wb.instructions)

    def features(self, wb: WindowBatch) -> torch.Tensor:
        """f^t (B, n_s, D): phi on the current frame o^t (index w-1) and the instruction."""
        t = self.cfg.window - 1
        tokens, pad = self._text(wb)
        return self.encoder(wb.rgb[:, :, t], wb.pointmap[:, :, t], wb.valid[:, :, t], tokens, pad)

    def latents(self, wb: WindowBatch, branch: str) -> torch.Tensor:
        """Standardised VAE latents (B, V, T, C, h, w) of a branch: cached, or encoded now."""
        if branch in wb.latents:
            return wb.latents[branch]
        _needs_the_window(wb, f"encoding the {branch} latents")
        with torch.no_grad():
            if branch == "pointmap":
                return self.vaes[branch].encode_frames(self.pointmap_input(wb), wb.valid)
            return self.vaes[branch].encode_frames(wb.rgb)

    def pointmap_input(self, wb: WindowBatch, frames: slice = slice(None)) -> torch.Tensor:
        """The pointmap VAE's input (B, V, T', 3, H, W) of the batch's frames `frames`."""
        return self.coding.encode(wb.geometry(frames))

    def pointmap_metres(self, wb: WindowBatch, x: torch.Tensor, frames: slice) -> torch.Tensor:
        """Metres (B, V, T', H, W, 3) of pointmap-VAE outputs x (B, V, T', 3, H, W), seen from the
        cameras of the batch's frames `frames`."""
        return self.coding.decode(x, wb.geometry(frames))

    # --------------------------------------------------------------- training
    def loss(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict]:
        """L_pm + L_rgb + L_vq on a batch, and per-term / codebook metrics (floats)."""
        wb = self.window_batch(batch)
        q = self.nsvq(self.features(wb), train=self.training)
        w = self.cfg.window
        fw = None if wb.frame_mask is None else wb.frame_mask[:, w:]
        total = q.loss
        metrics = {"loss_vq": float(q.loss.detach())}
        for name, branch in self.branches.items():
            lat = self.latents(wb, name)
            term = branch.loss(lat[:, :, :w], lat[:, :, w:], q.quantized, fw)
            metrics[f"loss_{name}"] = float(term.detach())
            total = total + term
        metrics["loss"] = float(total.detach())
        metrics.update(q.metrics())
        metrics["dead_codes"] = self.nsvq.dead_codes()
        return total, metrics

    def forward(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict]:
        """Same as `loss` (so a DistributedDataParallel wrapper syncs gradients)."""
        return self.loss(batch)

    def on_train_step_end(self, step: int) -> dict:
        """Call after each optimiser step (step = steps done): dead-code replacement on schedule."""
        n = self.nsvq.maybe_replace(step)
        return {"replaced_codes": n} if n else {}

    # --------------------------------------------------------------- inference
    @torch.no_grad()
    def encode_codes(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """Hard code indices (B, n_s) of each window's current frame and instruction."""
        return self.nsvq(self.features(self.window_batch(batch)), train=False).indices

    def code_vectors(self, indices: torch.Tensor) -> torch.Tensor:
        """Codebook rows (B, n_s, D) of code indices (B, n_s)."""
        return self.nsvq.codebook[indices.to(self.nsvq.codebook.device).long()]

    @torch.no_grad()
    def predict_future(
        self,
        batch: Mapping[str, Any],
        codes: torch.Tensor | None = None,
        steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> dict:
        """Sample the next w frames per branch given the past w (and codes, default: encoded).

        Returns "codes" (B, n_s), and per enabled branch "<branch>/latents" (B, V, w, C, h, w);
        "pointmap" (B, V, w, H, W, 3) in metres; "rgb" (B, V, w, H, W, 3) in [0, 1].
        """
        wb = self.window_batch(batch)
        _needs_the_window(wb, "predicting the future")
        if codes is None:
            codes = self.nsvq(self.features(wb), train=False).indices
        vec = self.code_vectors(codes)
        out: dict[str, torch.Tensor] = {"codes": codes}
        w = self.cfg.window
        future = slice(w, 2 * w)
        for name, branch in self.branches.items():
            past = self.latents(wb, name)[:, :, :w]
            lat = branch.sample(past, vec, steps, generator)
            out[f"{name}/latents"] = lat
            img = self.vaes[name].decode_frames(lat)
            decode = self.cfg.diffusion.decode
            if decode != "absolute":
                decoded_last = self.vaes[name].decode_frames(past[:, :, -1:])
                combine = self._observed_plus_change if decode == "residual" else self._observed_where_still
                img = combine(wb, name, img, decoded_last)
            out[name] = self.pointmap_metres(wb, img, future) if name == "pointmap" else input_to_rgb(img)
        return out

    def _observed_where_still(self, wb: WindowBatch, branch: str, decoded: torch.Tensor, decoded_last: torch.Tensor):
        """The plain decode where it differs from the decoded last past latent by more than the
        motion threshold, the last observed frame elsewhere (model input space, (B, V, w, 3, H, W)).
        The decoder's error on what does not move is then not added to the prediction."""
        t = self.cfg.window - 1
        if branch == "rgb":
            change = (input_to_rgb(decoded) - input_to_rgb(decoded_last)).abs().amax(dim=-1)
            moving = (change > COMPOSITE_RGB_CHANGE).unsqueeze(3)
            return torch.where(moving, decoded, wb.rgb[:, :, t : t + 1])
        w = self.cfg.window
        future = slice(w, 2 * w)
        metres = self.pointmap_metres(wb, decoded, future) - self.pointmap_metres(wb, decoded_last, future)
        moving = (metres.norm(dim=-1) > MOVING_THRESHOLD_M).unsqueeze(3)
        observed = self.pointmap_input(wb, slice(t, t + 1))
        return torch.where(moving | ~wb.valid[:, :, t : t + 1], decoded, observed)

    def _observed_plus_change(self, wb: WindowBatch, branch: str, decoded: torch.Tensor, decoded_last: torch.Tensor):
        """The last observed frame plus the decoded change (model input space, (B, V, w, 3, H, W));
        pointmap pixels the last frame does not see keep the plain decode."""
        t = self.cfg.window - 1
        if branch == "rgb":
            return (wb.rgb[:, :, t : t + 1] + decoded - decoded_last).clamp(-1.0, 1.0)
        seen = wb.valid[:, :, t : t + 1]
        return torch.where(seen, self.pointmap_input(wb, slice(t, t + 1)) + decoded - decoded_last, decoded)

    @torch.no_grad()
    def evaluate_future(
        self,
        batch: Mapping[str, Any],
        steps: int | None = None,
        generator: torch.Generator | None = None,
        chamfer_points: int = 2048,
        moving_threshold_m: float = MOVING_THRESHOLD_M,
    ) -> dict:
        """Future-prediction quality against copying the last past frame (raw and through the VAE).

        Pointmaps: Chamfer distance (mm; predicted points taken at target-valid pixels) and
        per-pixel L1 and median error (mm, `motion_pixels.pixel_errors`), each also over the moving
        pixels only (true displacement from the last past frame above moving_threshold_m), with
        the moving fraction and the threshold; RGB: PSNR (dB).
        """
        wb = self.window_batch(batch)
        pred = self.predict_future(batch, steps=steps, generator=generator)
        w = self.cfg.window
        res: dict[str, float] = {}
        if "pointmap" in self.branches:
            tgt, tv = wb.metres[:, :, w:], wb.valid[:, :, w:, 0]
            last = wb.metres[:, :, w - 1 : w].expand_as(tgt)
            last_v = wb.valid[:, :, w - 1 : w, 0].expand_as(tv)
            masks = MotionMasks.of_frames(last, last_v, tgt, tv, moving_threshold_m)
            observed = self.latents(wb, "pointmap")  # encoded once: the copy-last decode and the change ratio
            last_frame = slice(w - 1, w)
            vae_last = self.pointmap_metres(
                wb, self.vaes["pointmap"].decode_frames(observed[:, :, last_frame]), last_frame
            ).expand_as(tgt)
            for tag, p, pv in (
                ("", pred["pointmap"], tv),
                ("copy_last_", last, last_v),
                ("copy_last_vae_", vae_last, tv),
            ):
                res.update({f"{tag}{k}": v for k, v in pixel_errors(p, pv, tgt, masks).items()})
                res[f"{tag}chamfer_mm"] = _mean_chamfer(p, pv, tgt, tv, chamfer_points)
                res[f"{tag}chamfer_moving_mm"] = _mean_chamfer(p, pv & masks.moving, tgt, masks.moving, chamfer_points)
            res["moving_fraction"] = masks.moving_fraction()
            res["moving_threshold_m"] = masks.threshold_m
            res["latent_change_ratio"] = latent_change_ratio(pred["pointmap/latents"], observed[:, :, w - 1 :])
        if "rgb" in self.branches:
            tgt = input_to_rgb(wb.rgb[:, :, w:])
            res["rgb_psnr"] = psnr(pred["rgb"], tgt)
            res["copy_last_rgb_psnr"] = psnr(input_to_rgb(wb.rgb[:, :, w - 1 : w]).expand_as(tgt), tgt)
        return res


def _needs_the_window(wb: WindowBatch, what: str) -> None:
    """InputError when a batch holds only its current frame's pixels but `what` needs the whole window's."""
    if wb.current_only:
        raise InputError(
            None,
            f"{what} needs every frame of the window, and this batch holds only the current frame's pixels "
            "(FrameWindowDataset.item(current_only=True), for training on cached latents)",
        )


def latent_change_ratio(predicted: torch.Tensor, observed: torch.Tensor) -> float:
    """RMS of the predicted change from the last past latent over the RMS of the true change:
    0 for a predictor that copies the last frame, about 1 for one that moves as much as the scene.

    predicted (B, V, w, C, h, w'); observed (B, V, 1 + w, C, h, w'): the last past latent, then the true future.
    """
    last, future = observed[:, :, :1], observed[:, :, 1:]
    true = (future - last).pow(2).mean().sqrt()
    return float((predicted - last).pow(2).mean().sqrt() / true) if float(true) > 0 else float("nan")


def _mean_chamfer(pred: torch.Tensor, pv: torch.Tensor, tgt: torch.Tensor, tv: torch.Tensor, max_points: int) -> float:
    """Chamfer (mm) averaged over all (sample, view, frame) pointmaps of shape (..., H, W, 3)."""
    p, pvf = pred.reshape(-1, *pred.shape[-3:]), pv.reshape(-1, *pv.shape[-2:])
    t, tvf = tgt.reshape(-1, *tgt.shape[-3:]), tv.reshape(-1, *tv.shape[-2:])
    vals = [chamfer_mm(p[i], pvf[i], t[i], tvf[i], max_points, seed=i) for i in range(p.shape[0])]
    vals = [v for v in vals if v == v]
    return sum(vals) / len(vals) if vals else float("nan")
