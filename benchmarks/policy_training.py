"""Training steps per second of the tiny policy on real samples, per speed setting, against the old path.

    python benchmarks/policy_training.py --data CONVERTED [--steps 300] [--rounds 2] [--threads 1]
                                         [--variants reference,fused,cache,fused+cache]

Each variant trains the `tiny` policy (no latents, its preset's batch and image size) for --steps on
the converted dataset, through the whole `geomola train-policy` path (data loading, augmentation,
loss, backward, optimiser). The figure is the median of the logged training rates, i.e. set-up
excluded. Variants: `reference` (the per-tensor Adam loop, every view decoded on every draw),
`fused` (`optim.fused`, the fused Adam kernel: off by default, see OptimConfig), `cache`
(`options.view_cache_mb`, decoded views kept in memory: the default), `fused+cache` (both). Rounds
alternate the variants so that a change of load on a shared machine hits each alike; the load
average is printed beside the figures.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# the repository root instead of this folder, whose module names (e.g. inspect.py) shadow the stdlib's
sys.path[:] = [str(REPO)] + [p for p in sys.path if Path(p or ".").resolve() != REPO / "benchmarks"]

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402

from benchmarks._machine import machine_line  # noqa: E402

VARIANTS = {
    "reference": {"optim.fused": False, "options.view_cache_mb": 0},
    "fused": {"optim.fused": True, "options.view_cache_mb": 0},
    "cache": {},
    "fused+cache": {"optim.fused": True},
}


def steps_per_second(data: Path, steps: int, overrides: dict) -> float:
    """Median logged training rate (optimiser steps/s) of one tiny no-latents run of `steps` steps."""
    from geomola.runs.config import load_config
    from geomola.train.policy import run_train_policy

    values = {
        "train.steps": steps,
        "train.epochs": None,
        "train.ckpt_every": 10**9,
        "train.log_every": 25,
        "model.no_latents": True,
        **overrides,
    }
    cfg = load_config("policy/tiny", None, values)
    with tempfile.TemporaryDirectory() as tmp:
        run_train_policy(cfg, data, Path(tmp) / "run", log=lambda m: None)
        rows = [json.loads(line) for line in (Path(tmp) / "run" / "metrics.jsonl").read_text().splitlines()]
    rates = [r["samples_per_s"] for r in rows if r.get("split") == "train" and r.get("samples_per_s")]
    return statistics.median(rates[1:] or rates) / cfg.train.batch_size  # the first window holds warm-up


def main() -> None:
    """Measure every chosen variant --rounds times, alternating, and print the table."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="a converted dataset (e.g. ALOHA sim demos)")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    args = ap.parse_args()
    chosen = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = sorted(set(chosen) - set(VARIANTS))
    if unknown:
        ap.error(f"--variants: unknown {unknown}; choose from {', '.join(VARIANTS)}")
    if not (args.data / "manifest.json").is_file():
        ap.error(f"--data {args.data}: not a converted dataset (no manifest.json)")

    import torch

    torch.set_num_threads(args.threads)
    print(machine_line(), flush=True)
    rates: dict[str, list[float]] = {v: [] for v in chosen}
    for r in range(args.rounds):
        for v in chosen:
            rates[v].append(steps_per_second(args.data, args.steps, VARIANTS[v]))
            print(f"round {r + 1} {v}: {rates[v][-1]:.1f} steps/s", flush=True)
    print(machine_line())
    ref = max(rates["reference"]) if "reference" in rates else None
    print(f"{'variant':<12} {'steps/s (best)':>15} {'vs reference':>13}")
    for v, xs in rates.items():
        gain = f"{max(xs) / ref:.2f}x" if ref else "-"
        print(f"{v:<12} {max(xs):>15.1f} {gain:>13}")


if __name__ == "__main__":
    main()
