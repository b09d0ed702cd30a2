"""The pointmap VAE's reconstruction error on held-out episodes, per dataset and per setting (issue 19,
item 2: what it takes to bring the median below 10 mm).

    python benchmarks/pointmap_vae.py --data aloha=DATA [--data rlbench=DATA ...] [--heldout aloha=10 ...]
                                      [--variant "NAME KEY=VALUE ..." ...] [--work DIR] [--threads 1]
                                      [--json FILE]

For every dataset and every variant, the VAE stage of `geomola pretrain --preset tiny --stage vae`
runs with the variant's overrides (the RGB VAE, then the pointmap VAE started from its weights) on
the dataset's training episodes; `--heldout NAME=K` holds K episodes out (the run's seeded split,
`data.val_episodes`; default 1). It prints the pointmap error in mm over valid pixels -- median,
p90 and mean on the training and on the held-out frames -- with the training time, and writes them
to `--json` (default WORK/pointmap_vae.json). The default variant is `tiny` (the preset unchanged);
a variant is a name and `--set` overrides, e.g. `--variant "long vae_train.steps=6000"`. Each
(dataset, variant) run lives in WORK/DATASET-VARIANT and is reused when finished.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:] = [str(REPO)] + [p for p in sys.path if Path(p or ".").resolve() != REPO / "benchmarks"]

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from collections.abc import Sequence  # noqa: E402
from typing import Any  # noqa: E402

GOAL_MM = 10.0  # issue 19: held-out median below this


def parse_pairs(items: Sequence[str], flag: str) -> dict[str, str]:
    """NAME=VALUE items -> {NAME: VALUE}; ValueError naming the flag and the bad item."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip() or not value.strip():
            raise ValueError(f"{flag}: expected NAME=VALUE, got {item!r}")
        out[name.strip()] = value.strip()
    return out


def parse_variant(text: str) -> tuple[str, dict[str, Any]]:
    """'NAME KEY=VALUE ...' -> (NAME, overrides); ValueError for a missing name or a bad override."""
    from geomola.runs.config import parse_override

    name, *overrides = text.split()
    if not name or "=" in name:
        raise ValueError(f"--variant: a name first, then KEY=VALUE overrides; got {text!r}")
    return name, dict(parse_override(o) for o in overrides)


def vae_report(data: Path, out: Path, overrides: dict[str, Any], heldout: int) -> dict[str, Any]:
    """Train (or reuse) one VAE stage and return its pointmap and RGB figures and the seconds it took."""
    from geomola.runs.config import load_config
    from geomola.train.pretrain import run_pretrain

    metrics = out / "vae" / "metrics.json"
    timing = out / "seconds.json"
    if metrics.is_file() and timing.is_file():
        return {**json.loads(metrics.read_text()), **json.loads(timing.read_text())}
    cfg = load_config("pretrain/tiny", None, {**overrides, "data.val_episodes": heldout})
    t0 = time.perf_counter()
    report = run_pretrain(cfg, data, out, stage="vae", resume=out.exists(), log=lambda m: None)["vae"]
    seconds = {"seconds": time.perf_counter() - t0}
    timing.write_text(json.dumps(seconds))
    return {**report, **seconds}


def row(dataset: str, variant: str, r: dict[str, Any]) -> str:
    """One printed line: train and held-out median / p90 / mean mm, the time, and the goal's verdict."""
    pm = r["pointmap"]

    def fig(split: str) -> str:
        s = pm.get(split)
        return "-" if s is None else f"{s['median_mm']:.1f} / {s['p90_mm']:.1f} / {s['mean_mm']:.1f}"

    val = pm.get("val")
    verdict = "-" if val is None else ("below" if val["median_mm"] < GOAL_MM else "above")
    return f"{dataset:10s} {variant:14s} {fig('train'):>22s} {fig('val'):>22s} {r['seconds']:8.0f} {verdict:>9s}"


def main(argv: Sequence[str] | None = None) -> int:
    """Run every (dataset, variant) VAE stage, print the table, write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", action="append", required=True, metavar="NAME=PATH", help="a converted dataset")
    ap.add_argument("--heldout", action="append", default=[], metavar="NAME=K", help="episodes held out (default 1)")
    ap.add_argument("--variant", action="append", default=[], metavar='"NAME KEY=VALUE ..."')
    ap.add_argument("--work", type=Path, default=Path("/tmp/geomola-pointmap-vae"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    try:
        datasets = {k: Path(v) for k, v in parse_pairs(args.data, "--data").items()}
        heldout = {k: int(v) for k, v in parse_pairs(args.heldout, "--heldout").items()}
        variants = dict(parse_variant(v) for v in args.variant) if args.variant else {"tiny": {}}
    except ValueError as exc:
        ap.error(str(exc))
    unknown = sorted(set(heldout) - set(datasets))
    if unknown:
        ap.error(f"--heldout names no --data: {', '.join(unknown)}")
    missing = [str(p) for p in datasets.values() if not (p / "manifest.json").is_file()]
    if missing:
        ap.error(f"not a converted dataset (no manifest.json): {', '.join(missing)}")

    from benchmarks._machine import machine_figures, machine_line
    from geomola.runs.threads import set_threads

    set_threads(args.threads)
    print(machine_line(), flush=True)
    print(f"{'dataset':10s} {'variant':14s} {'train med/p90/mean mm':>22s} {'held-out med/p90/mean':>22s} "
          f"{'train s':>8s} {'< 10 mm':>9s}")  # fmt: skip
    results = []
    for name, path in datasets.items():
        for variant, overrides in variants.items():
            r = vae_report(path, args.work / f"{name}-{variant}", overrides, heldout.get(name, 1))
            print(row(name, variant, r), flush=True)
            results.append({"dataset": name, "path": str(path), "variant": variant, "overrides": overrides, **r})
    out = args.json or args.work / "pointmap_vae.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": machine_figures(), "goal_mm": GOAL_MM, "runs": results}, indent=2))
    print(f"figures: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
