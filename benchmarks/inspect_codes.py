"""Speed of the inspect-codes encoding pass against the bare dataset read of the same frames.

    python benchmarks/inspect_codes.py [--data OUT --latents RUN] [--episodes 8 --length 40 --size 64]
                                 [--batch-size 32] [--repeats 2] [--device cpu|cuda]

Without --data/--latents: a synthetic dataset (tests/fixtures/synthetic.py) and a randomly
initialised model of the `tiny` pretrain preset (speed does not depend on the weights). In one
run it prints frames/s of (1) the bare read of every frame's RGB + pointmap arrays
(`ds.read_frames`, the floor), (2) the frame loader alone (read, resize, normalise, collate),
(3) the whole encoding pass (loader + frozen encoder + codebook), and the ratio (3)/(1); then the
seconds of the next-keypose probe on those codes (`--no-probe` in inspect-codes skips it).
"""

from __future__ import annotations

import os
import sys

# This file shares its name with the standard library's `inspect`: run as a script, its own folder
# must leave sys.path before anything imports `inspect` (torch does).
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

import argparse  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from benchmarks._machine import machine_line  # noqa: E402
from benchmarks.timing import best_time  # noqa: E402


def tiny_run(ds, run_dir: Path, device: str):
    """A LoadedRun with a fresh `tiny`-preset latent model for the dataset's first camera."""
    from dataclasses import replace

    from geomola.models.latent_model import LatentModel
    from geomola.models.pretrain_presets import get_preset
    from geomola.models.text import WordTokenizer
    from geomola.runs.latent_run import LoadedRun

    cfg = get_preset("tiny")
    b = ds.statistics.scene_bounds
    vocab = WordTokenizer.from_texts([i for r in ds.episodes for i in r.instructions] or ["none"]).vocab()
    cfg = replace(
        cfg,
        cameras=(ds.camera_names[0],),
        bounds_lo=tuple(b.lo),
        bounds_hi=tuple(b.hi),
        text=replace(cfg.text, kind="builtin", vocab=vocab),
    )
    torch.manual_seed(0)
    model = LatentModel.from_config(cfg).to(device).eval().requires_grad_(False)
    return LoadedRun(run_dir, 0, model)


def main() -> None:
    """Parse flags, build or open the inputs, time the three passes and print the figures."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path)
    p.add_argument("--latents", type=Path)
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--length", type=int, default=40)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(machine_line(), flush=True)

    from torch.utils.data import DataLoader

    from geomola.data.dataset import open_dataset
    from geomola.data.windows import FrameWindowDataset, collate_windows
    from geomola.eval.inspect_codes import probe_section
    from geomola.runs.codes import encode_frames
    from geomola.runs.latent_run import load_run

    with tempfile.TemporaryDirectory() as tmp:
        if args.data is None:
            from tests.fixtures.synthetic import write_synthetic_dataset

            data = write_synthetic_dataset(
                Path(tmp) / "ds", n_episodes=args.episodes, length=args.length, size=(args.size, args.size)
            )
        else:
            data = args.data
        ds = open_dataset(data)
        run = load_run(args.latents, device=args.device) if args.latents else tiny_run(ds, Path(tmp), args.device)
        cams = list(run.cfg.cameras)
        episodes = list(range(len(ds)))
        n = sum(ds.episodes[e].length for e in episodes)
        names = [f"{c}/{k}" for c in cams for k in ("rgb", "pointmap")]

        def bare() -> None:
            for e in episodes:
                ds.read_frames(e, list(range(ds.episodes[e].length)), names)

        def loader_only() -> None:
            windows = FrameWindowDataset(
                ds, episodes=episodes, window=1, cameras=cams, image_size=tuple(run.cfg.image_size)
            )
            for _ in DataLoader(windows, batch_size=args.batch_size, collate_fn=collate_windows):
                pass

        def encode() -> dict:
            codes = encode_frames(run, ds, episodes, batch_size=args.batch_size, show_progress=False)
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            return codes

        codes = encode()  # warm-up (allocator, kernels)
        t_bare, t_load, t_enc = (best_time(f, args.repeats) for f in (bare, loader_only, encode))
        probe: dict = {}
        t_probe = best_time(lambda: probe.update(probe_section(ds, episodes, codes, run.num_codes)), args.repeats)
        print(
            f"dataset {data}: {len(episodes)} episodes, {n} frames, cameras {cams}, model image "
            f"{tuple(run.cfg.image_size)}, batch {args.batch_size}, device {args.device}, threads {args.threads}"
        )
        print(f"bare read (rgb + pointmap)   {n / t_bare:9.1f} frames/s")
        print(f"frame loader only            {n / t_load:9.1f} frames/s")
        print(
            f"encoding pass (loader+model) {n / t_enc:9.1f} frames/s  ({100 * t_bare / t_enc:.1f} % of the bare read)"
        )
        print(f"probe ({probe['samples']} samples, {probe['status']})  {t_probe:9.2f} s")


if __name__ == "__main__":
    main()
