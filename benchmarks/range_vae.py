"""The pointmap VAE over range along the camera rays instead of world xyz (issue 19, item 2: an
experiment, not a toolkit option yet).

    python benchmarks/range_vae.py --data DATA --vae-run RUN [--steps 1500] [--augment] [--json FILE]

RUN is a finished `tiny` VAE stage on DATA (e.g. WORK/rlbench-tiny of `benchmarks/pointmap_vae.py`):
its RGB VAE is the start, as for the world-xyz pointmap VAE, and its `vae/metrics.json` is the
reference printed beside. The run's seeded split, frames (64x64, the first camera) and VAE loop
(`vae_train` batch and steps, Adam at `vae_optim.lr` with linear warm-up and cosine decay, the masked
L1 loss) are used unchanged; only the input differs: each valid pixel's distance from the camera
centre, scaled to [-1, 1] by the training frames' range and repeated on the VAE's 3 input channels.
The error is that of the points o + r' * d (d the pixel's true ray), in mm over valid pixels. The
camera must be static (its first frame's centre is used for every frame). `--augment` trains on
`options.vae_augment`'s random zoom, shift and mirror with the value scale only (no turn or per-axis
shift, which would make the 3 equal channels differ).
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:] = [str(REPO)] + [p for p in sys.path if Path(p or ".").resolve() != REPO / "benchmarks"]

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

from benchmarks._machine import machine_line  # noqa: E402


def current_frames(ds, episodes: list[int], m) -> tuple[torch.Tensor, torch.Tensor]:
    """World points (N, H, W, 3) in metres and valid masks (N, H, W) of every frame of `episodes`."""
    from geomola.models.vae import PointmapNormalizer
    from geomola.runs.samples import frame_windows

    windows = frame_windows(ds, episodes, m, 1, 1)
    norm = PointmapNormalizer(m.bounds_lo, m.bounds_hi)
    samples = [windows[i] for i in range(len(windows))]
    x = torch.stack([torch.as_tensor(s["pointmap_past"][-1][0]) for s in samples])  # (N, 3, H, W)
    valid = torch.stack([torch.as_tensor(s["valid_past"][-1][0, 0]) for s in samples]).bool()
    return norm.denormalize(x.movedim(1, -1)), valid


class RangeCoding:
    """Range from the camera centre <-> the VAE's [-1, 1] input, by a box around the training ranges."""

    def __init__(self, origin: torch.Tensor, train_ranges: torch.Tensor):
        lo, hi = float(train_ranges.quantile(0.001)), float(train_ranges.quantile(0.999))
        pad = 0.05 * (hi - lo)
        self.origin, self.lo, self.hi = origin, lo - pad, hi + pad

    def ranges(self, points: torch.Tensor) -> torch.Tensor:
        """(..., H, W) distance of each point from the camera centre (NaN where invalid)."""
        return (points - self.origin).norm(dim=-1)

    def encode(self, points: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """((N, 3, H, W) input, 0 where invalid; (N, 1, H, W) valid)."""
        r = torch.nan_to_num(self.ranges(points), nan=self.lo)
        x = (2.0 * (r - self.lo) / (self.hi - self.lo) - 1.0) * valid
        return x.unsqueeze(1).expand(-1, 3, -1, -1).contiguous(), valid.unsqueeze(1)

    def decode(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) VAE output -> (N, H, W) range in metres (the channels' mean)."""
        return (x.mean(dim=1) + 1.0) * 0.5 * (self.hi - self.lo) + self.lo


def errors_mm(vae, coding: RangeCoding, points: torch.Tensor, valid: torch.Tensor) -> dict[str, float]:
    """Median, p90 and mean point error in mm over valid pixels (along each pixel's true ray)."""
    errs = []
    vae.eval()
    with torch.no_grad():
        for i in range(0, len(points), 32):
            p, v = points[i : i + 32], valid[i : i + 32]
            x, mask = coding.encode(p, v)
            r = coding.decode(vae.reconstruct(x, mask))
            errs.append(((r - coding.ranges(p)).abs() * 1000.0)[v])
    e = torch.cat(errs)
    return {"median_mm": float(e.median()), "p90_mm": float(e[:2_000_000].quantile(0.9)), "mean_mm": float(e.mean())}


def train_range_vae(cfg, m, vae_run: Path, coding: RangeCoding, points, valid, steps: int, augment: bool = False):
    """The pointmap VAE started from the run's RGB VAE, fitted on range inputs with `tiny`'s VAE loop."""
    from geomola.models.vae import init_pointmap_vae_from_rgb, load_diffusers_vae
    from geomola.models.vae_augment import AugmentRanges, augment_frames

    range_augment = AugmentRanges(value_yaw_deg=0.0, value_shift=0.0)

    vae = init_pointmap_vae_from_rgb(load_diffusers_vae(vae_run / "vae" / "rgb", m.vae))
    opt = torch.optim.Adam(vae.parameters(), lr=cfg.vae_optim.lr)
    warm = max(1, cfg.vae_optim.warmup_steps)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1.0 + math.cos(math.pi * min(s, steps) / steps))
    )
    x_all, m_all = coding.encode(points, valid)
    g = torch.Generator().manual_seed(cfg.train.seed)
    vae.train()
    for step in range(steps):
        idx = torch.randint(0, len(x_all), (cfg.vae_train.batch_size,), generator=g)
        x, mask = x_all[idx], m_all[idx]
        if augment:
            x, mask = augment_frames(x, mask, range_augment, g)
        loss, _ = vae.reconstruction_loss(x, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 250 == 0:
            print(f"step {step}/{steps}: loss {loss.item():.4f}", flush=True)
    return vae


def main() -> None:
    """Train the range VAE on the run's training episodes; print its errors beside the run's world-xyz VAE."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="the converted dataset the VAE run was trained on")
    ap.add_argument("--vae-run", type=Path, required=True, help="a finished tiny VAE stage on DATA (RUN/vae/rgb)")
    ap.add_argument("--steps", type=int, help="optimiser steps (default: the preset's vae_train.steps)")
    ap.add_argument("--augment", action="store_true", help="random zoom, shift, mirror and range scale")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(machine_line(), flush=True)
    from geomola.data.union import open_datasets
    from geomola.errors import GeomolaError
    from geomola.runs.config import load_run_config
    from geomola.runs.samples import fill_pretrain_from_dataset, pretrain_split

    try:
        ds = open_datasets([args.data])
        cfg = fill_pretrain_from_dataset(load_run_config(args.vae_run), ds)
        reference = json.loads((args.vae_run / "vae" / "metrics.json").read_text())["pointmap"]
    except (GeomolaError, OSError, KeyError, ValueError) as exc:
        sys.exit(f"error: {exc}")
    m = cfg.latent_config()
    steps = args.steps or cfg.vae_train.steps
    train_eps, val_eps = pretrain_split(cfg, ds)
    cam = m.cameras[0] if m.cameras else ds.episode(0).camera_names[0]
    origin = torch.as_tensor(ds.episode(0).extrinsics(cam)[0][:3, 3], dtype=torch.float32)
    train_pts, train_valid = current_frames(ds, train_eps, m)
    coding = RangeCoding(origin, (train_pts - origin).norm(dim=-1)[train_valid])
    start = time.time()
    vae = train_range_vae(cfg, m, args.vae_run, coding, train_pts, train_valid, steps, args.augment)
    result = {
        "steps": steps,
        "augment": args.augment,
        "seconds": round(time.time() - start, 1),
        "range_box_m": [coding.lo, coding.hi],
    }
    result["train"] = errors_mm(vae, coding, train_pts, train_valid)
    if val_eps:
        result["val"] = errors_mm(vae, coding, *current_frames(ds, val_eps, m))
    result["world_xyz_reference"] = reference
    for split in ("train", "val"):
        if split in result:
            r, w = result[split], reference.get(split, {})
            print(
                f"{split}: range VAE median {r['median_mm']:.1f} mm, p90 {r['p90_mm']:.1f}; "
                f"world-xyz VAE of {args.vae_run}: median {w.get('median_mm', float('nan')):.1f}, "
                f"p90 {w.get('p90_mm', float('nan')):.1f}"
            )
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
