"""Conversion speed against the bare decode of the same raw files, and peak memory vs. episode count.

    python benchmarks/convert.py [--sources rlbench,calvin,aloha] [--repeats 3] [--rss]

For each source, in one run: frames/s of only decoding the raw files the converter reads (the
floor: PNG/npz/HDF5+JPEG decode and pickle loads), frames/s of `convert` with 1 and 2 jobs, and
the ratios the issue sets goals for (1 job >= 70 % of the bare decode; 2 jobs >= 1.6x one job).
With --rss, peak RSS of a conversion subprocess for fixtures of 10 and of 100 episodes.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from benchmarks.timing import best_time  # noqa: E402

SHARED = REPO.parent / "shared" / "data"


def rlbench_bare_decode(raw: Path, cameras=("front",)) -> int:
    """Decode every PNG and pickle the RLBench converter reads; returns the frame count."""
    from geomola.pipelines.safe_pickle import load_restricted

    frames = 0
    for ep in sorted(raw.glob("*/episodes/episode*")):
        obs = load_restricted(ep / "low_dim_obs.pkl")._observations
        load_restricted(ep / "variation_descriptions.pkl")
        for t in range(len(obs)):
            for cam in cameras:
                cv2.imread(str(ep / f"{cam}_rgb" / f"{t}.png"))
                cv2.imread(str(ep / f"{cam}_depth" / f"{t}.png"))
        frames += len(obs)
    return frames


def make_source(name: str):
    """The source object and raw folder for a benchmark, or None if its inputs are missing."""
    if name == "rlbench":
        from geomola.pipelines.rlbench import RLBenchSource

        raw = SHARED / "rlbench" / "open_drawer"
        return (RLBenchSource(), raw, lambda: rlbench_bare_decode(raw)) if raw.exists() else None
    if name == "calvin":
        from benchmarks.fixtures_for_bench import calvin_bench

        return calvin_bench()
    if name == "aloha":
        from benchmarks.fixtures_for_bench import aloha_bench

        return aloha_bench()
    raise SystemExit(f"unknown source {name}")


def bench_source(name: str, repeats: int) -> dict | None:
    """Bare decode vs convert with 1 and 2 jobs, for one source."""
    from geomola.pipelines.driver import ConvertOptions, convert

    made = make_source(name)
    if made is None:
        print(f"{name}: inputs not available, skipped")
        return None
    source, raw, bare = made
    n_frames = bare()
    result = {"source": name, "frames": n_frames, "bare_fps": n_frames / best_time(bare, repeats)}
    tmp = Path(tempfile.mkdtemp(prefix=f"bench-{name}-"))
    for jobs in (1, 2):
        out = tmp / f"out{jobs}"

        def run():
            shutil.rmtree(out, ignore_errors=True)
            convert(source, raw, out, ConvertOptions(jobs=jobs, show_progress=False))

        result[f"convert_{jobs}job_fps"] = n_frames / best_time(run, repeats)
    shutil.rmtree(tmp, ignore_errors=True)
    result["ratio_1job_vs_bare"] = result["convert_1job_fps"] / result["bare_fps"]
    result["speedup_2jobs"] = result["convert_2job_fps"] / result["convert_1job_fps"]
    return result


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sources", default="rlbench,calvin,aloha")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rss", action="store_true", help="also measure peak RSS for 10 and 100 episodes")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = ap.parse_args()
    results = []
    for name in args.sources.split(","):
        r = bench_source(name, args.repeats)
        if r is None:
            continue
        print(
            f"{name:8s} {r['frames']:5d} frames | bare decode {r['bare_fps']:8.1f} fr/s | convert 1 job {r['convert_1job_fps']:7.1f} fr/s "
            f"({r['ratio_1job_vs_bare']:.0%} of bare; goal >= 70%) | 2 jobs {r['convert_2job_fps']:7.1f} fr/s ({r['speedup_2jobs']:.2f}x; goal >= 1.6x)"
        )
        if args.rss:
            rss = bench_rss(name)
            r["peak_rss_mb"] = rss
            print(
                f"{name:8s} peak RSS: {rss[10]:.0f} MB for 10 episodes, {rss[100]:.0f} MB for 100 episodes (must not grow with the count)"
            )
        results.append(r)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
