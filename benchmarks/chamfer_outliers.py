"""Future-pointmap Chamfer with and without statistical outlier removal (open3d), on a real dataset.

    python benchmarks/chamfer_outliers.py --data OUT [--latents RUN] [--windows 16] [--gap 1]
                                          [--neighbours 20] [--std-ratio 2.0] [--max-points 2048]

Prints (1) the data's own copy-last figure: Chamfer between stored frames t and t + gap of every
depth camera at the stored image size, raw and with outliers removed from both point sets, and the
share of points removed, on the held-out episodes (the run's split, else a third); (2) with --latents:
the model's predicted futures against copy-last-frame on the run's held-out windows, raw and cleaned.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _line(name: str, r: dict, prefix: str = "") -> str:
    """One printed row: raw and cleaned Chamfer and the points removed."""
    return (
        f"{name:<28} raw {r[prefix + 'raw']:7.2f} mm   cleaned {r[prefix + 'clean']:7.2f} mm   "
        f"removed {100 * r[prefix + 'removed_pred']:.1f} % / {100 * r[prefix + 'removed_true']:.1f} % of points"
    )


def main() -> None:
    """Parse flags, measure both figures, print them."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--latents", type=Path)
    p.add_argument("--windows", type=int, default=16)
    p.add_argument("--gap", type=int, default=1, help="frames between the pair (data figure)")
    p.add_argument("--neighbours", type=int, default=20)
    p.add_argument("--std-ratio", type=float, default=2.0)
    p.add_argument("--max-points", type=int, default=2048)
    p.add_argument("--steps", type=int, default=None, help="DDPM steps when sampling (default: the model's)")
    args = p.parse_args()
    torch.set_num_threads(1)

    import geomola
    from geomola.data.sampling import split_episodes
    from geomola.eval.future_chamfer import frame_pair_chamfer, future_chamfer
    from geomola.runs.latent_run import load_run
    from geomola.runs.samples import frame_windows

    clean = {"neighbours": args.neighbours, "std_ratio": args.std_ratio}
    ds = geomola.open_dataset(args.data)
    run = load_run(args.latents, device="cpu") if args.latents else None
    _, val = split_episodes(len(ds), run.val_episodes if run else 0.34, run.val_seed if run else 0)
    episodes = val or list(range(len(ds)))
    print(f"dataset {args.data}: episodes {episodes}; outlier removal k={args.neighbours}, std ratio {args.std_ratio}")
    for cam in [c.name for c in ds.manifest.cameras if c.has_depth]:
        rows = []
        for e in episodes:
            ep = ds.episode(e)
            ts = np.linspace(0, ep.length - 1 - args.gap, min(args.windows, ep.length - args.gap)).round().astype(int)
            rows.append(
                frame_pair_chamfer(ep, cam, [(int(t), int(t) + args.gap) for t in ts], args.max_points, **clean)
            )
        mean = {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}
        print(_line(f"data {cam} t vs t+{args.gap} (stored)", mean))
    if run is None:
        return
    m = run.cfg
    windows = frame_windows(ds, episodes, m, m.window, run.stride, run.future)  # as in its pretraining
    idx = [int(i) for i in np.linspace(0, len(windows) - 1, min(args.windows, len(windows))).round()]
    res = future_chamfer(run.model, windows, idx, steps=args.steps, max_points=args.max_points, **clean)
    print(f"run {args.latents} (step {run.step}), {len(idx)} held-out windows at {m.image_size[0]}x{m.image_size[1]}:")
    print(_line("  predicted future", res, "model_"))
    print(_line("  copy last frame", res, "copy_last_"))


if __name__ == "__main__":
    main()
