"""Conversion speed against the bare decode of the same raw files, where each frame's time goes,
and peak memory vs. episode count.

    python benchmarks/convert.py [--sources rlbench,calvin,aloha] [--stores pointmap,depth] [--repeats 3] [--rss] [--json FILE]
    python benchmarks/convert.py --codecs            # compressors side by side on the stored images
    python benchmarks/convert.py --frames-per-task 4,8,16,32

Each source has `--episodes` episodes (16: one full shard, so that the run's fixed cost is spread as in a
real conversion; RLBench links its 3 real demos in turn). For each source, in one run: frames/s of only
reading and decoding the raw files the converter
reads (the floor: PNG/npz/HDF5+JPEG decode and pickle loads), frames/s of `convert` with 1 and 2
jobs, and the ratios the issue sets goals for (1 job >= 70 % of the bare decode; 2 jobs >= 1.6x
one job). Then one more run of each, timed per stage (geomola.data.stage_times), prints
milliseconds per frame per stage beside the floor's own read and decode: with 2 jobs the
parent's stages and the workers' (summed over both) apart, `wait` being the parent idle on them.
Each figure is measured per `--stores` choice (pointmaps, or depth with the cameras), with the
milliseconds a reader then spends per pointmap (derived from depth where depth is stored) and per
RGB frame, one frame per call in random order.
With --rss, peak RSS of a conversion subprocess for fixtures of 10 and of 100 episodes. --codecs
prints, per blosc compressor, level, shuffle and thread count, the stored fraction and the compress and
decompress time per frame of each source's RGB and float16 pointmaps; --frames-per-task the 1-job
frames/s per number of frames decoded per call.
The load average and thread settings it ran under are printed first.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from benchmarks.timing import best_time  # noqa: E402
from geomola.data.stage_times import STAGES, StageTimes, recording, stage  # noqa: E402

SHARED = REPO.parent / "shared" / "data"
WORKERS = "workers/"
EPISODES = 16  # one full shard at the default --episodes-per-shard: a run's fixed cost spread as in real use


def rlbench_bare_decode(raw: Path, cameras=("front",)) -> int:
    """Read and decode every PNG and pickle the RLBench converter reads; returns the frame count."""
    import cv2

    from geomola.pipelines.safe_pickle import load_restricted

    frames = 0
    for ep in sorted(raw.glob("*/episodes/episode*")):
        with stage("read"):
            obs = load_restricted(ep / "low_dim_obs.pkl")._observations
            load_restricted(ep / "variation_descriptions.pkl")
        for t in range(len(obs)):
            for cam in cameras:
                for kind in ("rgb", "depth"):
                    with stage("read"):
                        data = np.fromfile(ep / f"{cam}_{kind}" / f"{t}.png", np.uint8)
                    with stage("decode"):
                        cv2.imdecode(data, cv2.IMREAD_COLOR)
        frames += len(obs)
    return frames


def repeated_rlbench(sample: Path, n_episodes: int) -> Path:
    """A task folder of `n_episodes` episodes linking to the real sample's demos in turn (0, 1, 2, 0, ...)."""
    demos = sorted((sample / "all_variations" / "episodes").iterdir(), key=lambda p: int(p.name[7:]))
    episodes = Path(tempfile.mkdtemp(prefix="bench-rlbench-")) / "open_drawer" / "all_variations" / "episodes"
    episodes.mkdir(parents=True)
    for i in range(n_episodes):
        (episodes / f"episode{i}").symlink_to(demos[i % len(demos)], target_is_directory=True)
    return episodes.parent.parent


def make_source(name: str, episodes: int = EPISODES):
    """The source object, raw folder and bare-decode function of a benchmark (`episodes` episodes), or None if
    its inputs are missing."""
    if name == "rlbench":
        from geomola.pipelines.rlbench import RLBenchSource

        sample = SHARED / "rlbench" / "open_drawer"
        if not sample.exists():
            return None
        raw = repeated_rlbench(sample, episodes)
        return RLBenchSource(), raw, lambda: rlbench_bare_decode(raw)
    if name == "calvin":
        from benchmarks.fixtures_for_bench import calvin_bench

        return calvin_bench(n_episodes=episodes)
    if name == "aloha":
        from benchmarks.fixtures_for_bench import aloha_bench

        return aloha_bench(n_episodes=episodes)
    raise SystemExit(f"unknown source {name}")


def timed(fn) -> tuple[StageTimes, float]:
    """One call of `fn` with its stages recorded; the stage times and the wall time."""
    times = StageTimes()
    with recording(times):
        start = time.perf_counter()
        fn()
        wall = time.perf_counter() - start
    return times, wall


def bench_source(name: str, repeats: int, store: str = "pointmap", episodes: int = EPISODES) -> dict | None:
    """Bare decode vs convert with 1 and 2 jobs for one source (points stored as `store`), then the
    per-stage times of each, and the read time of its pointmaps."""
    from geomola.pipelines.driver import ConvertOptions, convert

    made = make_source(name, episodes)
    if made is None:
        print(f"{name}: inputs not available, skipped")
        return None
    source, raw, bare = made
    n_frames = bare()
    result = {"source": name, "store": store, "frames": n_frames, "bare_fps": n_frames / best_time(bare, repeats)}
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-{name}-"))
    runs = {}
    for jobs in (1, 2):
        outs = iter(tmp / f"out{jobs}-{i}" for i in range(1_000_000))  # a fresh folder per run: no removal timed

        def run(times: StageTimes | None = None, jobs=jobs, outs=outs):
            convert(source, raw, next(outs), ConvertOptions(jobs=jobs, show_progress=False, times=times, store=store))

        result[f"convert_{jobs}job_fps"] = n_frames / best_time(run, repeats)
        runs[jobs] = run
    result["ratio_1job_vs_bare"] = result["convert_1job_fps"] / result["bare_fps"]
    result["speedup_2jobs"] = result["convert_2job_fps"] / result["convert_1job_fps"]
    floor_times, floor_wall = timed(bare)
    breakdown = {"floor": (floor_times, floor_wall)}
    for jobs, run in runs.items():
        times = StageTimes()
        start = time.perf_counter()
        run(times)
        breakdown[f"{jobs} job"] = (times, time.perf_counter() - start)
    result["bytes_per_frame"] = _stored_bytes(tmp / "out1-0") / n_frames
    result["read_ms"] = bench_read(tmp / "out1-0", repeats)
    shutil.rmtree(tmp, ignore_errors=True)
    result["ms_per_frame"] = {
        label: {**{k: 1e3 * v / n_frames for k, v in t.seconds.items()}, "wall": 1e3 * wall / n_frames}
        for label, (t, wall) in breakdown.items()
    }
    return result


def bench_read(data: Path, repeats: int, frames: int = 200) -> dict[str, float]:
    """Milliseconds per frame of what a data loader reads: one pointmap per call (`Episode.pointmap`, up to
    `frames` frames in a seeded random order) and one RGB frame per call, in a fresh `open_dataset` each repeat."""
    import geomola

    ds = geomola.open_dataset(data)
    rng = np.random.default_rng(0)
    picks = [(e, t) for e in range(len(ds)) for t in range(ds.episodes[e].length)]
    picks = [picks[i] for i in rng.permutation(len(picks))[:frames]]
    cameras = [c.name for c in ds.manifest.cameras if c.has_depth]

    def read(kind: str):
        fresh = geomola.open_dataset(data)
        for e, t in picks:
            ep = fresh.episode(e)
            for cam in cameras:
                ep.pointmap(cam, t) if kind == "pointmap" else ep.rgb(cam, t)

    return {kind: 1e3 * best_time(lambda k=kind: read(k), repeats) / len(picks) for kind in ("pointmap", "rgb")}


def bench_frames_per_task(name: str, repeats: int, sizes: list[int], episodes: int = EPISODES) -> dict[int, float]:
    """Frames/s of a 1-job conversion per number of frames decoded per call (and per worker task)."""
    from geomola.pipelines.driver import ConvertOptions, convert

    made = make_source(name, episodes)
    if made is None:
        return {}
    source, raw, bare = made
    n_frames = bare()
    tmp = Path(tempfile.mkdtemp(prefix=f"fpt-{name}-"))
    outs = iter(tmp / f"out{i}" for i in range(1_000_000))
    fps = {}
    for size in sizes:
        opts = ConvertOptions(show_progress=False, frames_per_task=size)
        fps[size] = n_frames / best_time(lambda: convert(source, raw, next(outs), opts), repeats)
    shutil.rmtree(tmp, ignore_errors=True)
    return fps


def _stored_bytes(folder: Path) -> int:
    """Bytes of every file in a dataset folder."""
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def print_breakdown(ms: dict[str, dict[str, float]]) -> None:
    """Milliseconds per frame per stage: the floor, 1 job, 2 jobs (parent | workers summed)."""
    names = [s for s in STAGES if any(s in m or WORKERS + s in m for m in ms.values())]
    names += sorted({k.removeprefix(WORKERS) for m in ms.values() for k in m} - set(names) - {"wall"})
    print(f"  {'ms per frame':14s} {'floor':>7s} {'1 job':>7s} {'2 jobs: parent':>15s} {'workers':>8s}")
    for n in names:
        cells = [ms["floor"].get(n), ms["1 job"].get(n), ms["2 job"].get(n), ms["2 job"].get(WORKERS + n)]
        print(
            f"  {n:14s} " + " ".join(f"{'' if c is None else f'{c:.3f}':>{w}s}" for c, w in zip(cells, (7, 7, 15, 8)))
        )
    other = [m["wall"] - sum(v for k, v in m.items() if k != "wall" and not k.startswith(WORKERS)) for m in ms.values()]
    print(
        f"  {'other':14s} "
        + " ".join(f"{c:>{w}.3f}" for c, w in zip(other, (7, 7, 15)))
        + "   (driver: discovery, plan, metadata)"
    )
    walls = [m["wall"] for m in ms.values()]
    print(f"  {'wall':14s} " + " ".join(f"{c:>{w}.3f}" for c, w in zip(walls, (7, 7, 15))))


SHUFFLES = {"noshuffle": 0, "shuffle": 1, "bitshuffle": 2}
CODECS = [  # (cname, clevel, shuffle): the store's default first
    ("lz4", 5, "shuffle"),
    ("lz4", 1, "shuffle"),
    ("lz4", 5, "bitshuffle"),
    ("lz4", 9, "bitshuffle"),
    ("zstd", 1, "shuffle"),
    ("zstd", 1, "bitshuffle"),
    ("zstd", 3, "bitshuffle"),
    ("blosclz", 5, "shuffle"),
]


def bench_codecs(name: str, repeats: int, threads=(1, 2), episodes: int = EPISODES) -> list[dict]:
    """Compress and decompress time per frame and stored size of each codec in CODECS (and blosc thread
    count), on the RGB and half-precision pointmaps `convert` stores for this source's benchmark inputs."""
    import numcodecs

    from geomola.data.store import ShardReader, is_image_array
    from geomola.pipelines.driver import ConvertOptions, convert

    made = make_source(name, episodes)
    if made is None:
        return []
    source, raw, _ = made
    out = Path(tempfile.mkdtemp(prefix=f"codecs-{name}-"))
    convert(source, raw, out / "data", ConvertOptions(show_progress=False))
    frames: dict[str, list[np.ndarray]] = {}
    for shard in sorted((out / "data" / "shards").iterdir()):
        reader = ShardReader(shard)
        for key, _ in reader.group.members(max_depth=None):
            if is_image_array(key) and hasattr(reader.group[key], "shape"):
                frames.setdefault(key.removeprefix("cameras/"), []).extend(reader.read(key, slice(None)))
    shutil.rmtree(out, ignore_errors=True)
    rows = []
    before = numcodecs.blosc.get_nthreads()
    try:
        for cname, clevel, shuffle in CODECS:
            for n_threads in threads:
                numcodecs.blosc.set_nthreads(n_threads)
                codec = numcodecs.Blosc(cname=cname, clevel=clevel, shuffle=SHUFFLES[shuffle])
                row = {"codec": f"{cname} {clevel} {shuffle}", "threads": n_threads}
                for key, values in frames.items():
                    encoded = [codec.encode(v) for v in values]
                    enc_s = best_time(lambda: [codec.encode(v) for v in values], repeats)
                    dec_s = best_time(lambda: [codec.decode(e) for e in encoded], repeats)
                    raw_bytes = sum(v.nbytes for v in values)
                    row[key] = {
                        "ratio": sum(len(e) for e in encoded) / raw_bytes,
                        "compress_ms": 1e3 * enc_s / len(values),
                        "decompress_ms": 1e3 * dec_s / len(values),
                    }
                rows.append(row)
    finally:
        numcodecs.blosc.set_nthreads(before)
    return rows


def print_codecs(name: str, rows: list[dict]) -> None:
    """One line per codec and thread count: stored fraction and ms per frame, per image array."""
    for row in rows:
        cells = [
            f"{k}: {v['ratio']:.3f} of raw, {v['compress_ms']:.3f} ms in, {v['decompress_ms']:.3f} ms out"
            for k, v in row.items()
            if isinstance(v, dict)
        ]
        print(f"  {name:8s} {row['codec']:22s} {row['threads']} thr | " + " | ".join(cells))


RSS_CHILD = """
import resource, sys
from pathlib import Path
sys.path.insert(0, {repo!r})
from benchmarks.fixtures_for_bench import rss_source
from geomola.pipelines.driver import ConvertOptions, convert
source, raw = rss_source({name!r}, Path({raw!r}), {n}, write={write})
if not {write}:
    convert(source, raw, Path({out!r}), ConvertOptions(show_progress=False))
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def bench_rss(name: str, counts=(10, 100)) -> dict:
    """Peak RSS (MB) of converting fixtures of 10 and 100 episodes, each in a fresh process."""
    out = {}
    for n in counts:
        tmp = Path(tempfile.mkdtemp(prefix=f"rss-{name}-"))
        for write in (True, False):  # the fixture is written by its own process first
            code = RSS_CHILD.format(
                repo=str(REPO), name=name, raw=str(tmp / "raw"), n=n, out=str(tmp / "out"), write=write
            )
            proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
            if proc.returncode:
                raise SystemExit(proc.stderr)
        out[n] = int(proc.stdout.strip().splitlines()[-1]) / 1024
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def load_line() -> str:
    """The load average and the thread settings, for the record."""
    one, five, _ = os.getloadavg()
    return f"load average {one:.2f} (1 min), {five:.2f} (5 min); OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sources", default="rlbench,calvin,aloha")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rss", action="store_true", help="also measure peak RSS for 10 and 100 episodes")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    ap.add_argument("--codecs", action="store_true", help="only compare compressors on each source's stored images")
    ap.add_argument("--frames-per-task", help="only compare these frames per decode call, e.g. 4,8,16,32 (1 job)")
    ap.add_argument("--stores", default="pointmap", help="how points are stored, each measured: pointmap,depth")
    ap.add_argument(
        "--episodes", type=int, default=EPISODES, help="episodes per source (RLBench: the 3 real demos in turn)"
    )
    args = ap.parse_args()
    print(load_line())
    results = []
    if args.codecs:
        for name in args.sources.split(","):
            rows = bench_codecs(name, args.repeats, episodes=args.episodes)
            print_codecs(name, rows)
            results.append({"source": name, "codecs": rows})
    if args.frames_per_task:
        sizes = [int(v) for v in args.frames_per_task.split(",")]
        for name in args.sources.split(","):
            fps = bench_frames_per_task(name, args.repeats, sizes, args.episodes)
            print(f"{name:8s} 1 job, frames per task: " + ", ".join(f"{k}: {v:.1f} fr/s" for k, v in fps.items()))
            results.append({"source": name, "frames_per_task_fps": fps})
    plain = [] if args.codecs or args.frames_per_task else args.sources.split(",")
    for name, store in [(n, st) for n in plain for st in args.stores.split(",")]:
        r = bench_source(name, args.repeats, store, args.episodes)
        if r is None:
            continue
        print(
            f"{name:8s} --store {store:8s} {r['frames']:5d} frames | bare decode {r['bare_fps']:8.1f} fr/s | convert 1 job {r['convert_1job_fps']:7.1f} fr/s "
            f"({r['ratio_1job_vs_bare']:.0%} of bare; goal >= 70%) | 2 jobs {r['convert_2job_fps']:7.1f} fr/s ({r['speedup_2jobs']:.2f}x; goal >= 1.6x)"
            f" | {r['bytes_per_frame'] / 1e3:.1f} kB stored per frame | read {r['read_ms']['pointmap']:.3f} ms per pointmap,"
            f" {r['read_ms']['rgb']:.3f} ms per RGB frame"
        )
        print_breakdown(r["ms_per_frame"])
        if args.rss and store == "pointmap":
            rss = bench_rss(name)
            r["peak_rss_mb"] = rss
            print(
                f"{name:8s} peak RSS: {rss[10]:.0f} MB for 10 episodes, {rss[100]:.0f} MB for 100 episodes (must not grow with the count)"
            )
        results.append(r)
    print(load_line())
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
