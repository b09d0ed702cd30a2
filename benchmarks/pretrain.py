"""Pretraining speed: latent-model training step per preset, the window loader, FLOP/s against a matmul.

    python benchmarks/pretrain.py [--presets tiny,rlbench] [--batch 8] [--repeats 3] [--warmup 1]
                                  [--threads N] [--workers 2] [--data CONVERTED]
                                  [--episodes 3 --length 24 --size 64] [--run RUN [--moving-threshold M] [--decode D] [--windows N] [--json F]]
                                  [--whole-run DATA [DATA ...] [--whole-run-work DIR] [--set KEY=VALUE ...]]

Per preset: samples/s of one training step of the motion-latent model (loss over the frozen
VAEs from raw frames, backward, AdamW on the trainable parameters) on a batch of --batch frame
windows at the preset's image size, window and stride; its FLOPs from torch's flop counter and
the achieved FLOP/s beside a large matmul measured just before it. Then the samples/s of a
DataLoader with --workers workers reading the tiny preset's windows (shuffled, one epoch, the
workers kept alive between epochs) against the tiny step's samples/s. Goals (issue 4): the loader
at least 5x the tiny step; the rlbench step at >= 30 % of the matmul FLOP/s.

Without --data a small synthetic dataset (one camera) is written first; the real RLBench sample,
once converted (`geomola convert`), can be passed as --data. Timings are best of --repeats.

With --whole-run DATA [DATA ...], the whole `tiny` run (`geomola pretrain --preset tiny`: both VAEs,
then the latent model with its cache and evaluation) is timed on each converted dataset in turn, stage
by stage, beside the dataset's frames. Goals (issue 19, item 4): at most 10 minutes for 10 demos of
100-200 frames, and the time growing no faster than the frames (the steps are fixed, not epochs).

With --run, a finished pretraining run's future prediction is evaluated again first, as
`geomola pretrain --eval` does but writing nothing into the run: future-pointmap L1 and Chamfer
over all pixels and over the moving ones (true displacement above --moving-threshold metres, the
run's setting by default) beside copying the last frame raw and through the pointmap VAE, on its
training and held-out windows (`--windows N` per split instead of the run's `options.eval_windows`;
`--json F` writes the figures).
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# the repository root instead of this folder, whose module names (e.g. inspect.py) shadow the stdlib's
sys.path[:] = [str(REPO)] + [p for p in sys.path if Path(p or ".").resolve() != REPO / "benchmarks"]

import argparse  # noqa: E402
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import torch  # noqa: E402
from torch.utils.data import DataLoader  # noqa: E402

from benchmarks._machine import machine_line  # noqa: E402
from benchmarks.matmul_flops import measure_matmul_flops, measure_step_flops  # noqa: E402
from benchmarks.timing import best_time  # noqa: E402
from geomola.models.pretrain_presets import FUTURE_DECODES  # noqa: E402


def preset_windows(name: str, ds: Any) -> tuple[Any, Any]:
    """The preset's latent-model config (filled from `ds`) and its frame windows over every episode."""
    from geomola.runs.config import load_config
    from geomola.runs.samples import fill_pretrain_from_dataset as fill_from_dataset
    from geomola.runs.samples import frame_windows

    cfg = fill_from_dataset(load_config(f"pretrain/{name}"), ds)
    m = cfg.latent_config()
    return m, frame_windows(ds, list(range(len(ds))), m, m.window, cfg.options.stride, cfg.options.future)


def step_rate(name: str, ds: Any, args: argparse.Namespace, matmul: float) -> float:
    """Print the preset's step samples/s and FLOP/s against `matmul`; return the samples/s."""
    from geomola.data.windows import collate_windows
    from geomola.models.latent_model import LatentModel

    m, windows = preset_windows(name, ds)
    batch = collate_windows([windows[i % len(windows)] for i in range(args.batch)])
    torch.manual_seed(0)
    model = LatentModel.from_config(m).train()
    params = model.trainable_parameters()
    opt = torch.optim.AdamW(params, lr=1e-4)

    def fwd_bwd() -> None:
        loss, _ = model.loss(batch)
        opt.zero_grad()
        loss.backward()

    def step() -> None:
        fwd_bwd()
        opt.step()

    step_s = best_time(step, args.repeats, args.warmup)
    flops = measure_step_flops(fwd_bwd)
    achieved = flops / step_s
    n_train = sum(p.numel() for p in params) / 1e6
    n_all = sum(p.numel() for p in model.parameters()) / 1e6
    h, w = m.image_size
    print(
        f"[{name}] {h}x{w}, window {m.window}, cameras {list(m.cameras)}, {n_train:.2f} M trainable / "
        f"{n_all:.2f} M parameters, batch {args.batch}"
    )
    print(
        f"[{name}] training step: {step_s * 1e3:.1f} ms = {args.batch / step_s:.3g} samples/s, "
        f"{flops / 1e9:.2f} GFLOP counted -> {achieved / 1e9:.2f} GFLOP/s = {100 * achieved / matmul:.1f} % "
        f"of the matmul's {matmul / 1e9:.1f} GFLOP/s"
    )
    return args.batch / step_s


def loader_rate(ds: Any, args: argparse.Namespace) -> tuple[float, int]:
    """Best samples/s over --repeats shuffled epochs of the tiny preset's windows, and the epoch's size."""
    from geomola.data.windows import collate_windows

    _, windows = preset_windows("tiny", ds)
    loader = DataLoader(
        windows,
        batch_size=args.batch,
        shuffle=True,
        num_workers=args.workers,
        persistent_workers=args.workers > 0,
        collate_fn=collate_windows,
    )
    best = 0.0
    for epoch in range(args.warmup + args.repeats):
        t = time.perf_counter()
        count = sum(len(b["episode"]) for b in loader)
        if epoch >= args.warmup:  # the first epoch also starts the workers
            best = max(best, count / (time.perf_counter() - t))
    return best, len(windows)


WHOLE_RUN_GOAL_S = 600.0  # issue 19: the tiny run on 10 demos of 100-200 frames within 10 minutes


def whole_run_seconds(data: Path, out: Path, overrides: dict[str, Any] | None = None) -> dict[str, float]:
    """Seconds of each stage of the `tiny` pretraining preset (with `overrides`, as `--set` takes them) on
    one converted dataset, and its frames."""
    from geomola.data.dataset import open_dataset
    from geomola.runs.config import load_config
    from geomola.train.pretrain import run_pretrain

    ds = open_dataset(data)
    frames = ds.num_frames
    cfg = load_config("pretrain/tiny", None, overrides or {})
    times, lines = {}, []
    for stage in ("vae", "latents"):
        start = time.perf_counter()
        run_pretrain(cfg, data, out, stage=stage, log=lines.append)
        times[stage] = time.perf_counter() - start
    figures = [line for line in lines if line.startswith(("pointmap VAE", "future pointmaps", "  "))]
    return {"episodes": len(ds), "frames": frames, **times, "total": sum(times.values()), "figures": figures}


def report_whole_runs(
    paths: list[Path], work: Path | None = None, matmul_n: int = 1024, overrides: dict[str, Any] | None = None
) -> None:
    """Time the tiny run on each dataset (in `work`, kept, or a temporary folder); print seconds per stage,
    the 10-minute goal, the run's VAE and future-prediction figures, and the growth. A matmul's FLOP/s,
    measured just before and after each run, is the machine's speed beside the time (machines differ)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, data in enumerate(paths):
            before = measure_matmul_flops(matmul_n, torch.float32, "cpu")
            r = whole_run_seconds(data, (work or Path(tmp)) / f"run{i}", overrides)
            after = measure_matmul_flops(matmul_n, torch.float32, "cpu")
            rows.append(r)
            print(
                f"tiny run on {data}: {r['episodes']} episodes, {r['frames']} frames: VAEs {r['vae']:.0f} s, "
                f"latent model {r['latents']:.0f} s, total {r['total']:.0f} s = {r['total'] / 60:.1f} min "
                f"(goal <= {WHOLE_RUN_GOAL_S / 60:.0f} min for 10 demos); reference matmul {before / 1e9:.1f} "
                f"GFLOP/s before, {after / 1e9:.1f} after; {machine_line()}",
                *r["figures"],
                sep="\n",
                flush=True,
            )
    for line in growth_lines(rows):
        print(line)


def growth_lines(rows: list[dict[str, float]]) -> list[str]:
    """One line per run after the first: its frames and total seconds as multiples of the first run's,
    and whether the time grew no faster than the frames."""
    base = rows[0]
    lines = []
    for r in rows[1:]:
        grow, data_grow = r["total"] / base["total"], r["frames"] / base["frames"]
        verdict = "no faster than the data" if grow <= data_grow else "FASTER than the data"
        lines.append(
            f"{r['frames']:.0f} vs {base['frames']:.0f} frames ({data_grow:.2f}x): time {grow:.2f}x, {verdict}"
        )
    return lines


def main() -> None:
    """Parse the options, prepare data, time each preset's step and the loader, print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="tiny,rlbench")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (0: leave as is; default 2, and for --whole-run what `geomola pretrain` picks: "
        "the preset's max_threads at most)",
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--matmul-n", type=int, default=1024)
    parser.add_argument("--data", type=Path, help="a converted dataset (default: a synthetic one)")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--length", type=int, default=24)
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--run", type=Path, help="a finished pretraining run: print its future-prediction figures")
    parser.add_argument("--moving-threshold", type=float, help="metres (default: the run's, 0.01)")
    parser.add_argument(
        "--decode", choices=FUTURE_DECODES, help="with --run: how latents become frames (default: the run's)"
    )
    parser.add_argument("--windows", type=int, help="with --run: windows per split (default: the run's eval_windows)")
    parser.add_argument("--json", type=Path, help="with --run: write the figures to this file")
    parser.add_argument(
        "--whole-run", type=Path, nargs="+", help="converted datasets: time the whole tiny run on each, then stop"
    )
    parser.add_argument("--whole-run-work", type=Path, help="with --whole-run: keep the runs here (default: temporary)")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="with --whole-run: a config override"
    )
    args = parser.parse_args()
    from geomola.runs.config import load_config, parse_override
    from geomola.runs.threads import set_threads

    overrides = dict(parse_override(o) for o in args.set)
    if args.whole_run and args.threads is None:  # as `geomola pretrain --preset tiny` picks
        set_threads(None, load_config("pretrain/tiny", None, overrides).options.max_threads)
    elif args.threads != 0:
        torch.set_num_threads(args.threads or 2)
    print(machine_line(), flush=True)

    import geomola

    if args.whole_run:
        report_whole_runs(args.whole_run, args.whole_run_work, args.matmul_n, overrides)
        return
    if args.run is not None:
        from geomola.errors import GeomolaError
        from geomola.train.pretrain import evaluate_pretrain

        print(f"future prediction of {args.run} (evaluated again, nothing written):")
        try:
            report = evaluate_pretrain(
                args.run,
                log=print,
                moving_threshold_m=args.moving_threshold,
                write=False,
                decode=args.decode,
                windows=args.windows,
            )
        except GeomolaError as exc:
            sys.exit(f"error: {exc}")
        if args.json:
            args.json.write_text(json.dumps(report, indent=1))
        if not args.presets:  # --presets "": the evaluation only
            return
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            from tests.fixtures.synthetic import write_synthetic_dataset

            data = write_synthetic_dataset(
                Path(tmp) / "ds", n_episodes=args.episodes, length=args.length, size=(args.size, args.size)
            )
            print(
                f"synthetic dataset: {args.episodes} episodes x {args.length} frames, 1 camera {args.size}x{args.size}"
            )
        ds = geomola.open_dataset(data)
        rates = {}
        for name in [p for p in args.presets.split(",") if p]:
            matmul = measure_matmul_flops(args.matmul_n, torch.float32, "cpu")  # beside each preset: same load
            rates[name] = step_rate(name, ds, args, matmul)
        loader, n = loader_rate(ds, args)
        line = (
            f"loader: {args.workers} workers, tiny windows ({n} per epoch, batch {args.batch}): {loader:.1f} samples/s"
        )
        if "tiny" in rates:
            line += f" = {loader / rates['tiny']:.1f}x the tiny step's {rates['tiny']:.1f} samples/s (goal >= 5x)"
        print(line)


if __name__ == "__main__":
    main()
