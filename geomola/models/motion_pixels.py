"""The pixels of a future frame that move, and future-pointmap errors over all, moving and static pixels.

Copying the last past frame is nearly perfect on the static pixels that make up most of a frame, so
an error over every pixel hides whether a prediction moves anything; the same error over the pixels
whose true displacement exceeds a threshold (1 cm by default) does not.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from geomola.models.vae import pointmap_error_mm

MOVING_THRESHOLD_M = 0.01


@dataclass(frozen=True)
class MotionMasks:
    """Pixel masks (..., H, W) of true future frames against the last past frame.

    valid: the future frame's valid pixels; moving: valid in both frames and displaced by more than
    threshold_m metres; static: valid in both and displaced by at most threshold_m.
    """

    valid: torch.Tensor
    moving: torch.Tensor
    static: torch.Tensor
    threshold_m: float

    @classmethod
    def of_frames(
        cls,
        last: torch.Tensor,
        last_valid: torch.Tensor,
        target: torch.Tensor,
        target_valid: torch.Tensor,
        threshold_m: float = MOVING_THRESHOLD_M,
    ) -> MotionMasks:
        """Masks of true future pointmaps `target` (..., H, W, 3) against `last` (same or broadcastable shape), metres."""
        if not threshold_m > 0:
            raise ValueError(f"moving-pixel threshold must be > 0 m, got {threshold_m}")
        last, target = torch.broadcast_tensors(last, target)
        tv = target_valid.bool() & torch.isfinite(target).all(-1)
        both = tv & last_valid.bool().expand_as(tv) & torch.isfinite(last).all(-1)
        shift = torch.where(both, (target.float() - last.float()).norm(dim=-1), torch.zeros((), device=target.device))
        moving = both & (shift > threshold_m)
        return cls(valid=tv, moving=moving, static=both & ~moving, threshold_m=float(threshold_m))

    def moving_fraction(self) -> float:
        """Moving pixels as a fraction of the pixels valid in both frames (NaN when there are none)."""
        n = int(self.moving.sum()) + int(self.static.sum())
        return int(self.moving.sum()) / n if n else float("nan")


def pixel_errors(pred: torch.Tensor, pred_valid: torch.Tensor, target: torch.Tensor, masks: MotionMasks) -> dict:
    """Per-pixel L1 (mean |dx|, |dy|, |dz|) and median Euclidean error in mm of a predicted future.

    Over the target-valid pixels (pm_l1_mm, pm_median_mm), the moving ones (pm_l1_moving_mm,
    pm_median_moving_mm) and the static ones (pm_l1_static_mm), each where `pred_valid` too; NaN
    for an empty set. Every future-pointmap report takes its L1 from here.
    """
    pv = pred_valid.bool().expand_as(masks.valid)
    out = {}
    for suffix, mask in (("", masks.valid), ("_moving", masks.moving), ("_static", masks.static)):
        err = pointmap_error_mm(pred, target, mask & pv)
        out[f"pm_l1{suffix}_mm"] = err["l1_mm"]
        if suffix != "_static":
            out[f"pm_median{suffix}_mm"] = err["median_mm"]
    return out
