"""`inspect-codes --transfer TUPLE --scenes K`: one fixed code tuple applied to K different scenes.

The pretrained denoisers predict the next w frames of each scene conditioned on the given tuple
instead of the scene's own codes (the paper's "cross-scenario motion latent consistency"). The
figure shows, per scene, the current and predicted (last future frame) RGB and pointmap height.
Displacement: per pixel of the first camera, predicted point at t + w minus the current point
passed through the same pointmap VAE (so the VAE's reconstruction error cancels), over the
pixels valid now; a point "moves" when it moved more than `move_threshold` metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from geomola.data.dataset import Dataset
from geomola.data.windows import collate_windows, denormalize_points
from geomola.errors import ConfigError
from geomola.eval.code_motion import describe_arm
from geomola.eval.plots import plot_transfer_grid
from geomola.runs.codes import first_instruction
from geomola.runs.latent_run import LoadedRun
from geomola.runs.samples import frame_windows

MOVE_THRESHOLD = 0.01  # m


@dataclass
class SceneResult:
    """Displacement statistics of one scene."""

    episode: int
    frame: int
    task: str
    encoded_codes: list[int]
    moving_fraction: float | None
    mean_displacement: list[float] | None


@dataclass
class TransferResult:
    """The transfer figure and its displacement statistics."""

    codes: list[int]
    move_threshold_m: float
    png: Path
    scenes: list[SceneResult]
    mean_displacement: list[float] | None
    description: str | None

    def as_dict(self) -> dict:
        """The report's `transfer` section."""
        return {
            "codes": self.codes,
            "move_threshold_m": self.move_threshold_m,
            "png": str(self.png),
            "scenes": [vars(s) for s in self.scenes],
            "mean_displacement": self.mean_displacement,
            "description": self.description,
        }


def pick_scenes(lengths: Sequence[int], k: int, first_frame: int) -> list[tuple[int, int]]:
    """K (position in `lengths`, frame) pairs spread over different episodes first, then over frames.

    Episodes are taken evenly spaced; when K exceeds their number, each episode gives several
    frames evenly spaced from `first_frame` (the first frame with a full past window) to its end.
    """
    if k < 1:
        raise ConfigError(f"--scenes must be >= 1, got {k}")
    n = len(lengths)
    if n == 0:
        raise ConfigError("no episodes to take transfer scenes from")
    eps = np.linspace(0, n - 1, min(k, n)).round().astype(int)
    per = int(np.ceil(k / len(eps)))
    out = []
    for r in range(per):
        for e in eps:
            if len(out) == k:
                break
            lo, hi = min(first_frame, lengths[e] - 1), lengths[e] - 1
            t = lo if per == 1 else int(round(lo + (hi - lo) * r / max(per - 1, 1)))
            if (int(e), t) not in out:
                out.append((int(e), t))
    return out


def displacement(
    pred: np.ndarray, ref: np.ndarray, valid: np.ndarray, threshold: float
) -> tuple[float | None, list[float] | None, np.ndarray]:
    """Fraction of valid pixels moving more than `threshold`, their mean displacement (x, y, z), and the moving vectors."""
    d = (pred - ref)[valid]
    if len(d) == 0:
        return None, None, np.zeros((0, 3))
    moving = d[np.linalg.norm(d, axis=-1) > threshold]
    mean = moving.mean(0).tolist() if len(moving) else None
    return float(len(moving) / len(d)), mean, moving


def transfer_tuple(
    run: LoadedRun,
    ds: Dataset,
    episodes: Sequence[int],
    codes: Sequence[int],
    scenes: int,
    png: str | Path,
    steps: int | None = None,
    seed: int = 0,
    move_threshold: float = MOVE_THRESHOLD,
) -> TransferResult:
    """Predict the future of K scenes under one code tuple, draw the grid PNG, measure the displacement."""
    model, cfg = run.model, run.cfg
    w, stride = run.window, run.stride
    lengths = [ds.episodes[e].length for e in episodes]
    picks = pick_scenes(lengths, scenes, (w - 1) * stride)
    scene_eps = sorted({episodes[p] for p, _ in picks})
    windows = frame_windows(ds, scene_eps, cfg, w, stride, run.future)
    starts = np.concatenate([[0], np.cumsum([ds.episodes[e].length for e in scene_eps])])
    items = [windows[int(starts[scene_eps.index(episodes[p])] + t)] for p, t in picks]
    batch = collate_windows(items)
    batch["instruction"] = [first_instruction(ds, episodes[p]) for p, _ in picks]
    device = next(model.parameters()).device
    code_t = torch.as_tensor([list(codes)] * len(items), dtype=torch.long, device=device)
    gen = torch.Generator(device=device).manual_seed(seed)
    own = model.encode_codes(batch).cpu().numpy()
    pred = model.predict_future(batch, codes=code_t, steps=steps, generator=gen)

    lo, hi = cfg.bounds_lo, cfg.bounds_hi
    single = windows.single_camera
    cur_pm = batch["pointmap_past"][:, -1] if single else batch["pointmap_past"][:, -1, 0]
    cur_valid = (batch["valid_past"][:, -1] if single else batch["valid_past"][:, -1, 0])[:, 0].numpy()
    cur_m = denormalize_points(cur_pm.permute(0, 2, 3, 1).numpy(), lo, hi)
    cur_m = np.where(cur_valid[..., None], cur_m, np.nan)
    ref = None
    if "pointmap" in pred:
        wb = model.window_batch(batch)
        lat = model.latents(wb, "pointmap")[:, :, w - 1 : w]
        ref = model.pointmap_metres(wb, model.vaes["pointmap"].decode_frames(lat), slice(w - 1, w))
        ref = ref[:, 0, 0].cpu().numpy()
    rows, results, all_moving = [], [], []
    for i, (p, t) in enumerate(picks):
        e = episodes[p]
        rgb_now = (batch["rgb_past"][i, -1] if single else batch["rgb_past"][i, -1, 0]).permute(1, 2, 0).numpy()
        row = {"title": f"ep {e} t={t} ({ds.episodes[e].task})", "rgb": (rgb_now + 1) / 2, "pointmap": cur_m[i]}
        frac, mean = None, None
        if "rgb" in pred:
            row["rgb_pred"] = pred["rgb"][i, 0, -1].cpu().numpy()
        if "pointmap" in pred:
            pm_pred = pred["pointmap"][i, 0, -1].cpu().numpy()
            row["pointmap_pred"] = np.where(cur_valid[i][..., None], pm_pred, np.nan)
            frac, mean, moving = displacement(pm_pred, ref[i], cur_valid[i], move_threshold)
            all_moving.append(moving)
        rows.append(row)
        results.append(SceneResult(int(e), int(t), ds.episodes[e].task, [int(c) for c in own[i]], frac, mean))
    png = plot_transfer_grid(rows, list(codes), png, (float(lo[2]), float(hi[2])))
    moving = np.concatenate(all_moving) if all_moving else np.zeros((0, 3))
    mean_all = moving.mean(0).tolist() if len(moving) else None
    desc = None
    if mean_all is not None:
        desc = describe_arm(np.array(mean_all), 0.0, np.array([1.0, 0.0, 0.0]), 0.0, 0.0)
    return TransferResult([int(c) for c in codes], move_threshold, Path(png), results, mean_all, desc)
