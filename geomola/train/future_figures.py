"""Predicted futures as pictures: for a few held-out windows, past | predicted | true future frames.

One PNG per window (written by `geomola pretrain --eval`): per camera a row of RGB and a row of the
pointmap coloured by height (z between the workspace bounds, invalid pixels grey), columns the w past
frames, the w predicted frames and the w true future frames, so a person sees at a glance whether
the model moves the scene the way it really moved.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

from geomola.data.preview import height_image, save_figure
from geomola.data.windows import collate_windows
from geomola.models.latent_model import LatentModel
from geomola.models.vae import input_to_rgb

FUTURES_DIR = "futures"
GROUPS = ("past", "predicted", "true")


def pick_windows(n_windows: int, k: int) -> list[int]:
    """k window indices spread evenly over 0..n_windows-1 (all of them when there are at most k)."""
    if n_windows <= k:
        return list(range(n_windows))
    return [int(round(i)) for i in np.linspace(0, n_windows - 1, k)]


def future_figure(
    frames: dict[str, np.ndarray], cameras: Sequence[str], z_range: tuple[float, float], title: str
) -> Figure:
    """The figure of one window.

    frames: "rgb_past|rgb_predicted|rgb_true" (V, w, H, W, 3) in [0, 1] and/or
    "pointmap_past|..." (V, w, H, W, 3) metres with NaN invalid; a branch the model lacks is left out.
    """
    kinds = [k for k in ("rgb", "pointmap") if f"{k}_true" in frames]
    w = frames[f"{kinds[0]}_true"].shape[1]
    rows = [(v, k) for v in range(len(cameras)) for k in kinds]
    fig = Figure(figsize=(1.7 * 3 * w + 0.4, 1.8 * len(rows) + 0.7), layout="constrained")
    axes = fig.subplots(len(rows), 3 * w, squeeze=False)
    for r, (v, kind) in enumerate(rows):
        for g, group in enumerate(GROUPS):
            seq = frames.get(f"{kind}_{group}")
            for j in range(w):
                ax = axes[r, g * w + j]
                ax.set_xticks([])
                ax.set_yticks([])
                if seq is None:
                    ax.set_visible(False)
                    continue
                img = seq[v, j] if kind == "rgb" else height_image(seq[v, j], *z_range)
                ax.imshow(np.clip(img, 0.0, 1.0), interpolation="nearest")
                offset = j - w + 1 if group == "past" else j + 1
                ax.set_title(f"{group} t{offset:+d}" if offset else f"{group} t", fontsize=7)
                if g == 0 and j == 0:
                    ax.set_ylabel(f"{cameras[v]}\n{'RGB' if kind == 'rgb' else 'height'}", fontsize=8)
    fig.suptitle(title, fontsize=9)
    return fig


@torch.no_grad()
def window_panels(model: LatentModel, sample: dict, steps: int | None, seed: int) -> dict[str, np.ndarray]:
    """Past, predicted and true frames of one window sample, per enabled branch, as numpy arrays."""
    batch = collate_windows([sample])
    wb = model.window_batch(batch)
    pred = model.predict_future(batch, steps=steps, generator=torch.Generator(device=wb.rgb.device).manual_seed(seed))
    w = model.cfg.window
    out: dict[str, np.ndarray] = {}
    if "rgb" in model.branches:
        rgb = input_to_rgb(wb.rgb[0]).cpu().numpy()  # (V, T, H, W, 3)
        out.update(rgb_past=rgb[:, :w], rgb_true=rgb[:, w:], rgb_predicted=pred["rgb"][0].cpu().numpy())
    if "pointmap" in model.branches:
        pm = wb.metres[0].cpu().numpy()
        out.update(
            pointmap_past=pm[:, :w], pointmap_true=pm[:, w:], pointmap_predicted=pred["pointmap"][0].cpu().numpy()
        )
    if not out:
        raise ValueError("model has neither an rgb nor a pointmap branch")
    return out


def write_future_figures(
    model: LatentModel,
    windows: torch.utils.data.Dataset,
    out: str | Path,
    k: int = 4,
    steps: int | None = None,
    seed: int = 0,
    split: str = "val",
    log: Callable[[str], None] | None = None,
) -> list[Path]:
    """One PNG per window for k windows spread over `windows`, into out/; returns the paths."""
    model.eval()
    cams = list(model.cfg.cameras)
    z_range = (float(model.cfg.bounds_lo[2]), float(model.cfg.bounds_hi[2]))
    paths = []
    for i in pick_windows(len(windows), k):
        sample = windows[i]
        frames = window_panels(model, sample, steps, seed + i)
        ep, t = int(sample["episode"]), int(sample["frame"])
        fig = future_figure(
            frames,
            cams,
            z_range,
            f"{split} window {i}: episode {ep}, t = {t} "
            f"(past {model.cfg.window} | predicted | true; height {z_range[0]:.3f}..{z_range[1]:.3f} m)",
        )
        paths.append(save_figure(fig, Path(out) / f"{split}_episode{ep}_t{t}.png", dpi=100))
    if log is not None and paths:
        log(f"predicted futures: {len(paths)} PNGs in {Path(out)}")
    return paths
