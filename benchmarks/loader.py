"""Training-input speed: webdataset tar shards against the random-access store, same samples, one run.

    python benchmarks/loader.py [--data OUT] [--for pretrain|policy] [--workers 0,2] [--batch 8]
                                [--episodes 8 --length 40 --size 64] [--shard-size 20MB] [--repeats 2]

Without --data it writes a synthetic dataset (2 cameras) first. It builds the sampler of --for
(frame windows or keypose samples) over every episode, exports it to tar shards in a temporary
folder, then reads one epoch of the same samples through a DataLoader in both ways: the map-style
sampler over the zarr store (shuffled, as the Trainer reads it) and `ShardSamples` over the tars
(shuffle buffer 1000, no resampling), with each worker count. It prints samples/s of each and the
ratio tar / store; the best of --repeats epochs is kept (the least disturbed by other load).
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# the repository root instead of this folder, whose module names (e.g. inspect.py) shadow the stdlib's
sys.path[:] = [str(REPO)] + [p for p in sys.path if Path(p or ".").resolve() != REPO / "benchmarks"]

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402

from benchmarks._machine import machine_line  # noqa: E402


def build_sampler(ds, kind: str):
    """The sampler whose samples both paths deliver: frame windows (pretrain) or keypose samples (policy)."""
    from geomola.data.keypose_samples import KeyposeSampleDataset
    from geomola.data.windows import FrameWindowDataset

    if kind == "pretrain":
        return FrameWindowDataset(ds, window=2, cameras=list(ds.camera_names))
    return KeyposeSampleDataset(ds, mode="trajectory", horizon=10, cameras=list(ds.camera_names))


def epoch_rate(loader: DataLoader, repeats: int) -> tuple[float, int]:
    """Best samples/s over `repeats` full passes of `loader`, and the samples of one pass."""
    best, count = 0.0, 0
    for _ in range(repeats):
        t, count = time.perf_counter(), 0
        for batch in loader:
            count += len(batch["episode"])
        best = max(best, count / (time.perf_counter() - t))
    return best, count


def main() -> None:
    """Parse the options, prepare data and export, time both paths, print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, help="a converted dataset (default: a synthetic one)")
    parser.add_argument("--for", dest="kind", choices=("pretrain", "policy"), default="pretrain")
    parser.add_argument("--workers", default="0,2")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--length", type=int, default=40)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--shard-size", default="20MB")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(machine_line(), flush=True)

    import geomola
    from geomola.data.sampling import ResumableSampler
    from geomola.data.wds_export import export_training_samples, parse_bytes
    from geomola.data.wds_input import ShardSamples

    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            from tests.fixtures.synthetic import write_synthetic_dataset

            t = time.perf_counter()
            data = write_synthetic_dataset(
                Path(tmp) / "ds",
                n_episodes=args.episodes,
                length=args.length,
                cameras=("front", "wrist"),
                size=(args.size, args.size),
            )
            print(
                f"synthetic dataset: {args.episodes} episodes x {args.length} frames, 2 cameras "
                f"{args.size}x{args.size} ({time.perf_counter() - t:.1f} s)"
            )
        ds = geomola.open_dataset(data)
        sampler = build_sampler(ds, args.kind)
        t = time.perf_counter()
        index = export_training_samples(
            ds, Path(tmp) / "wds", args.kind, {"train": sampler}, parse_bytes(args.shard_size)
        )
        shards = index["splits"]["train"]["shards"]
        mb = sum(s["bytes"] for s in shards) / 1e6
        print(
            f"export: {len(sampler)} {args.kind} samples -> {len(shards)} shards, {mb:.1f} MB "
            f"({len(sampler) / (time.perf_counter() - t):.1f} samples/s)"
        )
        print(f"{'workers':>7}  {'store samples/s':>15}  {'tar samples/s':>13}  {'tar/store':>9}")
        for workers in [int(w) for w in args.workers.split(",")]:
            common = dict(batch_size=args.batch, num_workers=workers, persistent_workers=workers > 0)
            store = DataLoader(sampler, sampler=ResumableSampler(len(sampler), seed=0, rank=0, world_size=1), **common)
            tars = DataLoader(
                ShardSamples(str(Path(tmp) / "wds"), batch_size=args.batch, resample=False, rank=0, world_size=1),
                **common,
            )
            store_rate, n_store = epoch_rate(store, args.repeats)
            tar_rate, n_tar = epoch_rate(tars, args.repeats)
            assert n_store == n_tar == len(sampler), (n_store, n_tar, len(sampler))
            print(f"{workers:>7}  {store_rate:>15.1f}  {tar_rate:>13.1f}  {tar_rate / store_rate:>8.2f}x")


if __name__ == "__main__":
    main()
