"""Random single-frame reads from a converted store, and what the chunk checksums cost of them.

    python benchmarks/store_read.py [--data OUT] [--cameras front] [--repeats 5]

Reads every frame of each camera's rgb and pointmap in a seeded random order through
`Dataset.read_frames` (what the samplers do), with fresh readers each pass, and prints the best
wall and CPU microseconds per frame read. It then times crc32c over the same compressed chunk
bytes alone: the part of each read that verifying the schema-1.1 checksums adds (0 for stores
written before 1.1, which have none). Without --data it converts the RLBench sample of
../shared/data first. Compare stores from before and after a change by running it on each.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from benchmarks.timing import best_time  # noqa: E402

SHARED = REPO.parent / "shared" / "data"


def read_pass(root: Path, jobs: list[tuple[int, int, str]]) -> tuple[float, float]:
    """(wall s, CPU s) of one pass of `jobs` = (episode, frame, name) reads with fresh readers."""
    import geomola

    ds = geomola.open_dataset(root)
    wall, cpu = time.perf_counter(), time.process_time()
    for e, f, name in jobs:
        ds.read_frames(e, f, [name])
    return time.perf_counter() - wall, time.process_time() - cpu


def chunk_bytes(root: Path, names: list[str]) -> list[bytes]:
    """The stored (compressed, sealed) bytes of every frame chunk of the image arrays `names` in every shard."""
    import numpy as np

    import geomola
    from geomola.data.store import _EMPTY

    ds = geomola.open_dataset(root)
    chunks = []
    for i in range(len(ds.manifest.shards)):
        reader = ds.shard(i)
        for name in names:
            for path in sorted((reader.path / name / "c").rglob("*")):
                if path.is_file():
                    data = path.read_bytes()
                    per = reader.array(name).shards[0]
                    index = np.frombuffer(data[-(16 * per + 4) : -4], "<u8").reshape(per, 2)
                    chunks += [data[int(o) : int(o + n)] for o, n in index if o != _EMPTY]
    return chunks


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="a converted dataset (default: convert the RLBench sample)")
    ap.add_argument("--cameras", default=None, help="comma-separated cameras (default: all of the dataset)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    import google_crc32c
    import numpy as np

    import geomola

    with tempfile.TemporaryDirectory() as tmp:
        root = args.data
        if root is None:
            from geomola.pipelines.driver import ConvertOptions, convert
            from geomola.pipelines.rlbench import RLBenchSource

            root = Path(tmp) / "open_drawer"
            convert(RLBenchSource(), SHARED / "rlbench" / "open_drawer", root, ConvertOptions(show_progress=False))
        ds = geomola.open_dataset(root)
        cams = args.cameras.split(",") if args.cameras else ds.camera_names
        names = [
            f"{c}/{f}"
            for c in cams
            for f in ("rgb", "pointmap")
            if f == "rgb" or next(x for x in ds.manifest.cameras if x.name == c).has_depth
        ]
        jobs = [(e, f, n) for e in range(len(ds)) for f in range(ds.episode(e).length) for n in names]
        jobs = [jobs[i] for i in np.random.default_rng(0).permutation(len(jobs))]
        passes = [read_pass(root, jobs) for _ in range(args.repeats)]
        wall, cpu = min(p[0] for p in passes), min(p[1] for p in passes)
        codecs = ds.shard(0).array(f"cameras/{names[0]}").metadata.codecs[0].codecs  # inner chunks' (sharding)
        sealed = type(codecs[-1]).__name__ == "Crc32cCodec"  # read directly: also for code from before 1.1
        chunks = chunk_bytes(root, [f"cameras/{n}" for n in names])
        crc = best_time(lambda: [google_crc32c.value(c) for c in chunks], args.repeats) if sealed else 0.0
        n = len(jobs)
        print(
            f"{root}: schema {ds.manifest.schema_version}, {n} frame reads of {', '.join(names)}, "
            f"{sum(map(len, chunks)) / len(chunks) / 1e3:.1f} kB stored per frame"
        )
        print(f"read: best wall {wall / n * 1e6:.1f} us/frame, best CPU {cpu / n * 1e6:.1f} us/frame")
        print(
            f"of which checksum verification: {crc / n * 1e6:.1f} us/frame"
            + ("" if sealed else " (the store has no chunk checksums)")
        )


if __name__ == "__main__":
    main()
