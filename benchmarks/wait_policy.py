"""A policy training step under OpenMP's default and passive wait policies, alone and beside busy processes.

    python benchmarks/wait_policy.py [--preset tiny] [--batch 8] [--threads 2] [--steps 20] [--warmup 3]
                                     [--policies default,passive] [--busy 0,1]

For each wait policy and each count of busy processes (pure-Python loops, one CPU each, started
first and stopped after), a fresh process runs `--steps` training steps (loss, backward, AdamW) of
the `--preset` policy on `--threads` torch threads, on a batch of `--batch` keypose samples of a
small synthetic dataset. OMP_WAIT_POLICY is given to that process at start (it is read once, when
torch is imported): unset (libgomp spins ~300,000 rounds before sleeping) or PASSIVE (sleeps at
once), as `geomola` commands run. Printed per row: the median and best step wall time, the CPU time
per step of the stepping process (all its threads: spinning shows as CPU beyond the work), and the
load average when the row started.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# the repository root instead of this folder, whose module names may shadow the stdlib's
sys.path[:] = [str(REPO)] + [p for p in sys.path if Path(p or ".").resolve() != REPO / "benchmarks"]

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

POLICIES = {"default": None, "passive": "PASSIVE"}
BUSY_LOOP = "while True: pass"


def child(args: argparse.Namespace) -> None:
    """In the stepping process: time the steps, print one JSON line of figures."""
    import torch

    from benchmarks._machine import machine_figures
    from benchmarks.policy import preset_batch
    from geomola.runs.threads import set_threads
    from tests.fixtures.synthetic import write_synthetic_dataset

    set_threads(args.threads)
    import geomola

    with tempfile.TemporaryDirectory() as tmp:
        ds = geomola.open_dataset(
            write_synthetic_dataset(Path(tmp) / "synthetic", n_episodes=2, length=12, size=(64, 64))
        )
        model, batch, _ = preset_batch(args.preset, ds, args.batch)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    model.train()
    walls, cpus = [], []
    for i in range(args.warmup + args.steps):
        t, c = time.perf_counter(), time.process_time()
        loss, _ = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= args.warmup:
            walls.append(time.perf_counter() - t)
            cpus.append(time.process_time() - c)
    figures = {"median_s": statistics.median(walls), "best_s": min(walls), "cpu_s": statistics.median(cpus)}
    print(json.dumps({**figures, "machine": machine_figures()}), flush=True)


def run_row(args: argparse.Namespace, policy: str, busy: int) -> dict:
    """Start BUSY busy loops, time the steps in a fresh process under wait POLICY, stop the loops."""
    loops = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(busy)]
    try:
        time.sleep(1.0 if busy else 0.0)  # let the loops take their CPUs
        load = os.getloadavg()[0]
        env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "OMP_NUM_THREADS")}
        if POLICIES[policy]:
            env["OMP_WAIT_POLICY"] = POLICIES[policy]
        cmd = [sys.executable, __file__, "--child", "--preset", args.preset, "--batch", str(args.batch)]
        cmd += ["--threads", str(args.threads), "--steps", str(args.steps), "--warmup", str(args.warmup)]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
        return {**json.loads(out.strip().splitlines()[-1]), "load_at_start": load}
    finally:
        for p in loops:
            p.kill()
            p.wait()


def main() -> None:
    """Parse the options; run every (policy, busy) row in a fresh process; print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--policies", default="default,passive", help=f"of {', '.join(POLICIES)}")
    parser.add_argument("--busy", default="0,1", help="counts of busy processes beside the steps")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    policies = [p for p in args.policies.split(",") if p]
    if any(p not in POLICIES for p in policies):
        parser.error(f"--policies: choose from {', '.join(POLICIES)}, got {args.policies!r}")
    busy_counts = [int(b) for b in args.busy.split(",") if b]
    print(
        f"{args.preset} policy training step, batch {args.batch}, {args.threads} torch threads, "
        f"median (best) of {args.steps} steps after {args.warmup}; {os.cpu_count()} CPUs",
        flush=True,
    )
    print(f"{'wait policy':>11}  {'busy':>4}  {'step (ms)':>16}  {'CPU/step (ms)':>13}  {'load at start':>13}")
    rows = {}
    for busy in busy_counts:
        for policy in policies:
            r = run_row(args, policy, busy)
            rows[policy, busy] = r
            step = f"{1e3 * r['median_s']:.1f} ({1e3 * r['best_s']:.1f})"
            print(
                f"{policy:>11}  {busy:>4}  {step:>16}  {1e3 * r['cpu_s']:>13.1f}  {r['load_at_start']:>13.2f}",
                flush=True,
            )
    for busy in busy_counts:
        if ("default", busy) in rows and ("passive", busy) in rows:
            ratio = rows["default", busy]["median_s"] / rows["passive", busy]["median_s"]
            print(f"beside {busy} busy: default / passive step time {ratio:.2f}x")


if __name__ == "__main__":
    main()
