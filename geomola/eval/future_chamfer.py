"""Future-pointmap Chamfer with and without statistical outlier removal (open3d).

The README blames "flying points" at depth edges (in the data, and smeared by the pointmap VAE)
for the gap between the model's Chamfer distance and copying the last frame. This measures both
figures on the same windows twice: raw, and after dropping outliers from each point set first.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from geomola.data.windows import collate_windows
from geomola.eval.outliers import NEIGHBOURS, STD_RATIO, inlier_mask
from geomola.models.vae import chamfer_mm


def clean_mask(
    points: torch.Tensor, valid: torch.Tensor, neighbours: int = NEIGHBOURS, std_ratio: float = STD_RATIO
) -> torch.Tensor:
    """The valid mask (H, W) of a pointmap (H, W, 3) less the pixels whose points are statistical outliers."""
    flat = valid.reshape(-1).bool().cpu().numpy()
    keep = np.zeros_like(flat)
    pts = points.reshape(-1, 3)[torch.from_numpy(flat).to(points.device)].float().cpu().numpy()
    keep[np.flatnonzero(flat)[inlier_mask(pts, neighbours, std_ratio)]] = True
    return torch.from_numpy(keep.reshape(valid.shape)).to(valid.device)


def pair_chamfer(
    pred: torch.Tensor,
    pred_valid: torch.Tensor,
    target: torch.Tensor,
    target_valid: torch.Tensor,
    max_points: int = 2048,
    seed: int = 0,
    **clean: Any,
) -> dict[str, float]:
    """Chamfer (mm) of one predicted and one true pointmap (H, W, 3): raw and with outliers removed.

    Also the fraction of valid points removed from each side.
    """
    pc, tc = clean_mask(pred, pred_valid, **clean), clean_mask(target, target_valid, **clean)
    n_p, n_t = max(int(pred_valid.sum()), 1), max(int(target_valid.sum()), 1)
    return {
        "raw": chamfer_mm(pred, pred_valid, target, target_valid, max_points, seed),
        "clean": chamfer_mm(pred, pc, target, tc, max_points, seed),
        "removed_pred": 1.0 - int(pc.sum()) / n_p,
        "removed_true": 1.0 - int(tc.sum()) / n_t,
    }


def _mean(rows: Sequence[dict[str, float]], prefix: str) -> dict[str, float]:
    """Means of the finite values of each key, keys prefixed."""
    keys = rows[0].keys() if rows else ()
    out = {}
    for k in keys:
        vals = [r[k] for r in rows if r[k] == r[k]]
        out[f"{prefix}{k}"] = float(np.mean(vals)) if vals else float("nan")
    return out


@torch.no_grad()
def future_chamfer(
    model: Any,
    windows: torch.utils.data.Dataset,
    indices: Sequence[int],
    batch_size: int = 4,
    steps: int | None = None,
    seed: int = 0,
    max_points: int = 2048,
    **clean: Any,
) -> dict[str, float]:
    """Chamfer of the model's predicted future pointmaps and of copy-last-frame, raw and cleaned, over windows.

    Predicted points are taken at target-valid pixels, as in `LatentModel.evaluate_future`.
    Returns model_raw, model_clean, copy_last_raw, copy_last_clean (mm) and the removed fractions.
    """

    model.eval()
    w = model.cfg.window
    g = torch.Generator(device=model.nsvq.codebook.device).manual_seed(seed)
    rows: dict[str, list[dict[str, float]]] = {"model_": [], "copy_last_": []}
    for start in range(0, len(indices), batch_size):
        batch = collate_windows([windows[i] for i in indices[start : start + batch_size]])
        wb = model.window_batch(batch)
        pred = model.predict_future(batch, steps=steps, generator=g)["pointmap"]
        tgt, tv = wb.metres[:, :, w:], wb.valid[:, :, w:, 0]
        last, last_v = wb.metres[:, :, w - 1], wb.valid[:, :, w - 1, 0]
        for b in range(tgt.shape[0]):
            for v in range(tgt.shape[1]):
                for j in range(w):
                    k = len(rows["model_"])
                    rows["model_"].append(
                        pair_chamfer(pred[b, v, j], tv[b, v, j], tgt[b, v, j], tv[b, v, j], max_points, k, **clean)
                    )
                    rows["copy_last_"].append(
                        pair_chamfer(last[b, v], last_v[b, v], tgt[b, v, j], tv[b, v, j], max_points, k, **clean)
                    )
    return {**_mean(rows["model_"], "model_"), **_mean(rows["copy_last_"], "copy_last_")}


def frame_pair_chamfer(
    episode: Any, camera: str, pairs: Sequence[tuple[int, int]], max_points: int = 2048, **clean: Any
) -> dict[str, float]:
    """Chamfer between stored frames (t, t + k) of one camera, raw and cleaned: the data's own copy-last figure."""
    rows = []
    for i, (a, b) in enumerate(pairs):
        pa = torch.from_numpy(episode.pointmap(camera, a))
        pb = torch.from_numpy(episode.pointmap(camera, b))
        rows.append(
            pair_chamfer(
                torch.nan_to_num(pa),
                torch.isfinite(pa).all(-1),
                torch.nan_to_num(pb),
                torch.isfinite(pb).all(-1),
                max_points,
                i,
                **clean,
            )
        )
    return _mean(rows, "")
