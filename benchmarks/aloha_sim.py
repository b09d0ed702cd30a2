"""Closed-loop success in the ALOHA sim, with and without motion latents, for a fixed CPU budget.

    python benchmarks/aloha_sim.py [--work DIR] [--demos 50] [--episodes 50] [--budget-minutes 30]
                                   [--pretrain-steps 300] [--size 64x64] [--policy-image-size N]
                                   [--policy-batch N] [--dense-stride N] [--fps-ratio F] [--rotary-scale F]
                                   [--policies with-latents,no-latents,no-latents@10,no-latents@25]
                                   [--set KEY=VALUE ...] [--json FILE] [--plot FILE]

1. record `--demos` scripted transfer-cube demonstrations (seeds 0, 1, ...; failures left out);
2. convert them (`geomola convert aloha`);
3. pretrain the `tiny` motion-latent model (`--pretrain-steps` steps for each VAE and the latents);
4. train the `tiny` policy (its preset's settings; `--policy-image-size`, `--policy-batch`,
   `--fps-ratio`, `--rotary-scale`, `--dense-stride` and `--set` override them) twice, with motion
   latents (condition `latents`, the default with a pretraining run: the codes instead of the
   instruction) and without (`--no-latents`: condition `language`), each for
   `--budget-minutes` of wall time on this machine's CPU threads (`--threads`): a throw-away probe
   run measures the step rate, and one run gets the steps that fit (set-up time counts), or exactly
   `--policy-steps`;
5. roll each policy out on `--episodes` episodes with seeds from 100000 (never recorded), and print
   success rates with their 95 % Wilson interval and the distribution of best reward stages (0-4)
   for both (all in the --json file too: rollout.success_wilson_95, rollout.stages).

`no-latents@N` is the no-latents policy trained on the first N demos only (a conversion of those),
for the data-efficiency figure: success against the number of demos, with its Wilson interval, in the
JSON (`data_efficiency`) and as a PNG (`--plot`, default WORK/data_efficiency.png).

Each policy's rollouts are kept in WORK/policy-NAME/rollout.json, and the table, the JSON and the PNG
cover every policy of WORK that has one: two processes (one per core) can train different
`--policies` into the same WORK, and `--policies none` then only reports.
Stages whose output already exists in --work are reused (delete the folder for a fresh run).
"""

from __future__ import annotations

import os
import sys

# run as a script, this folder comes first on sys.path, where benchmarks/inspect.py shadows the
# standard library's inspect module: put the repository there instead
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
sys.path.insert(0, os.path.dirname(_HERE))

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

from geomola.sim.rollout import DEFAULT_SEED, RolloutSummary  # noqa: E402

POLICIES = ("with-latents", "no-latents")


def parse_policy(name: str, demos: int) -> tuple[str, int | None]:
    """(kind, number of demos or None for all) of a policy name: with-latents, no-latents, no-latents@N."""
    kind, _, count = name.partition("@")
    if kind not in POLICIES or (count and (kind != "no-latents" or not count.isdigit())):
        raise ValueError(f"policy {name!r}: one of {', '.join(POLICIES)} or no-latents@N")
    n = int(count) if count else None
    if n is not None and not 1 <= n <= demos:
        raise ValueError(f"policy {name!r}: N must be in 1..{demos} (--demos)")
    return kind, n


def demo_subset(work: Path, raw: Path, n: int) -> Path:
    """The first `n` recorded demos (episode_0 .. episode_{n-1}, seeds 0 .. n-1), converted on their own."""
    from geomola.pipelines.aloha import AlohaSource
    from geomola.pipelines.driver import ConvertOptions, convert

    sub, data = work / f"raw-{n}" / raw.name, work / f"data-{n}"
    if not (data / "manifest.json").is_file():
        sub.mkdir(parents=True, exist_ok=True)
        for f in raw.iterdir():
            episode = f.stem.startswith("episode_") and f.suffix == ".hdf5"
            if (not episode or int(f.stem.split("_")[1]) < n) and not (sub / f.name).exists():
                (sub / f.name).symlink_to(f.resolve())
        convert(AlohaSource(), sub, data, ConvertOptions(show_progress=False))
    return data


def raw_folder(work: Path) -> Path:
    """Where the recorded demos of WORK lie."""
    return work / "raw" / "transfer-cube"


def record_and_convert(work: Path, demos: int, size: tuple[int, int], seed: int = 0) -> tuple[Path, dict]:
    """Scripted demos (seeds `seed`, `seed` + 1, ...) into work/raw, converted into work/data (reused when present)."""
    from geomola.pipelines.aloha import AlohaSource
    from geomola.pipelines.driver import ConvertOptions, convert
    from geomola.sim.recorder import record

    raw, data = raw_folder(work), work / "data"  # the converter names the task after the folder
    info: dict = {}
    if not (raw / "instructions.json").is_file():
        t0 = time.perf_counter()
        s = record(raw, task="transfer-cube", episodes=demos, seed=seed, height=size[0], width=size[1], fps=25)
        info = {"scripted_success": s.success_rate, "written": len(s.written), "record_s": time.perf_counter() - t0}
        print(
            f"recorded {len(s.written)}/{demos} demos (scripted success {s.success_rate:.0%}) "
            f"in {info['record_s']:.0f} s",
            flush=True,
        )
    if not (data / "manifest.json").is_file():
        t0 = time.perf_counter()
        m = convert(AlohaSource(), raw, data, ConvertOptions(show_progress=False))
        info.update(episodes=m.num_episodes, frames=m.num_frames, convert_s=time.perf_counter() - t0)
        print(f"converted {m.num_episodes} episodes, {m.num_frames} frames in {info['convert_s']:.0f} s", flush=True)
    return data, info


def pretrain_overrides(steps: int | None) -> dict:
    """The benchmarks' changes to the tiny pretraining preset: `steps` per VAE and for the latent model
    (None: the preset's steps), and a short evaluation and calibration."""
    shorter = {"options.eval_windows": 8, "options.calib_frames": 128}
    if steps is None:
        return shorter
    return {
        "train.steps": steps,
        "train.epochs": None,
        "train.ckpt_every": steps,
        "vae_train.steps": steps,
        "vae_train.ckpt_every": steps,
        "options.rgb_vae_steps": steps,
        **shorter,
    }


def pretrain(work: Path, data: Path, steps: int) -> tuple[Path, float]:
    """Tiny pretraining with `steps` steps per VAE and for the latent model (reused when done)."""
    from geomola.runs.config import load_config
    from geomola.train.pretrain import run_pretrain

    run = work / "pretrain"
    if (run / "latents" / "eval.json").is_file():
        return run, 0.0
    t0 = time.perf_counter()
    cfg = load_config("pretrain/tiny", None, pretrain_overrides(steps))
    run_pretrain(cfg, data, run, resume=run.exists(), log=lambda m: print(m, flush=True))
    return run, time.perf_counter() - t0


def training_rate(out: Path) -> float:
    """Optimiser steps per second of the run's last logged training window (pure training time)."""
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    train = [r for r in rows if r.get("split") == "train" and r.get("samples_per_s")]
    from geomola.runs.config import load_run_config

    batch = load_run_config(out).train.batch_size
    return float(train[-1]["samples_per_s"]) / batch


def train_for_budget(
    data: Path,
    out: Path,
    latents: Path | None,
    budget_s: float,
    overrides: dict,
    probe_steps: int = 100,
    steps: int | None = None,
    log: Callable[[str], None] | None = None,
) -> dict:
    """Train the tiny policy once, for `steps` or for as many as fit in `budget_s` of wall time.

    Without `steps`, a throw-away probe run of `probe_steps` (deleted after) measures the training
    rate (steps/s, from metrics.jsonl) and the set-up time; the one real run then gets the steps that
    fit in what is left, so its cosine schedule spans the whole run (resuming a finished run for more
    steps would restart the decay). The set-up and the probe count against the budget.
    """
    from geomola.runs.config import load_config
    from geomola.train.policy import run_train_policy

    log = log or (lambda m: print(m, flush=True))
    values = {"train.epochs": None, "train.ckpt_every": 1_000_000, "train.log_every": 25, **overrides}
    if latents is None:
        values["model.no_latents"] = True
    t0 = time.perf_counter()
    if steps is None:
        probe = out.with_name(out.name + ".probe")
        shutil.rmtree(probe, ignore_errors=True)
        cfg = load_config("policy/tiny", None, {**values, "train.steps": probe_steps})
        run_train_policy(cfg, data, probe, latents=latents, log=log)
        rate = training_rate(probe)
        probe_s = time.perf_counter() - t0
        shutil.rmtree(probe, ignore_errors=True)
        setup = max(0.0, probe_s - probe_steps / rate)  # codes, dataset, model: paid again by the real run
        steps = max(10, int(0.97 * (budget_s - probe_s - setup) * rate))
        log(f"probe: {rate:.1f} steps/s, set-up {setup:.0f} s -> {steps} steps")
    result = run_train_policy(
        load_config("policy/tiny", None, {**values, "train.steps": steps}), data, out, latents=latents, log=log
    )
    return {
        "steps": result["step"],
        "seconds": time.perf_counter() - t0,
        "final_loss": (result.get("train") or {}).get("loss"),
    }


def roll_out(policy_dir: Path, episodes: int, max_steps: int) -> RolloutSummary:
    """The policy on `episodes` unseen seeds."""
    from geomola.sim.rollout import load_policy, policy_env_settings, rollout

    policy = load_policy(policy_dir)
    return rollout(
        policy,
        episodes=episodes,
        seed=DEFAULT_SEED,
        max_steps=max_steps,
        policy_name=policy_dir.name,
        on_episode=lambda e: print(f"  {policy_dir.name} seed {e.seed}: best reward {e.max_reward}", flush=True),
        **policy_env_settings(policy),
    )


def main() -> None:
    """Run the benchmark and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/geomola-aloha-bench"))
    ap.add_argument("--demos", type=int, default=50)
    ap.add_argument("--episodes", type=int, default=50, help="rollout episodes per policy")
    ap.add_argument("--budget-minutes", type=float, default=30.0, help="wall time of each policy's training")
    ap.add_argument("--pretrain-steps", type=int, default=300)
    ap.add_argument("--size", default="64x64", help="recorded image size HxW")
    ap.add_argument("--max-steps", type=int, default=600, help="control steps per rollout episode")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (2 spin badly on a loaded 2-core machine)")
    # the policy's settings default to the `tiny` preset's (64 px, batch 8, keyframes only, 1/8 of the
    # scene tokens, rotary x10: the settings this benchmark measured); a flag overrides one of them
    ap.add_argument("--policy-image-size", type=int, help="model.image_size (preset: 64)")
    ap.add_argument("--policy-batch", type=int, help="train.batch_size (preset: 8)")
    ap.add_argument(
        "--policy-steps", type=int, help="train each policy for exactly this many steps (default: fill the budget)"
    )
    ap.add_argument("--dense-stride", type=int, help="options.dense_stride (preset: 0, keyframes only)")
    ap.add_argument("--fps-ratio", type=float, help="model.fps_ratio, the share of scene tokens kept (preset: 0.125)")
    ap.add_argument("--rotary-scale", type=float, help="model.rotary_scale (preset: 10)")
    ap.add_argument(
        "--policies",
        default="with-latents,no-latents",
        help="which policies to train and roll out (comma-separated): with-latents, no-latents, "
        "no-latents@N (the first N demos only), or none (report only); e.g. one per process, in parallel, "
        "once the shared recording and pretraining exist",
    )
    ap.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="another policy override, e.g. --set model.embedding_dim=96 (repeatable)",
    )
    ap.add_argument("--json", type=Path)
    ap.add_argument("--plot", type=Path, help="data-efficiency PNG (default: WORK/data_efficiency.png)")
    args = ap.parse_args()
    chosen = [p.strip() for p in args.policies.split(",") if p.strip() and p.strip() != "none"]
    try:
        kinds = {name: parse_policy(name, args.demos) for name in chosen}
    except ValueError as exc:
        ap.error(f"--policies: {exc}")

    import torch

    from benchmarks._machine import machine_line
    from geomola.cli.options import parse_size
    from geomola.runs.config import parse_override

    torch.set_num_threads(args.threads)
    print(machine_line(), flush=True)
    args.work.mkdir(parents=True, exist_ok=True)
    data, info = record_and_convert(args.work, args.demos, parse_size(args.size))
    latents, pre_s = None, 0.0
    if any(kind == "with-latents" for kind, _ in kinds.values()):
        latents, pre_s = pretrain(args.work, data, args.pretrain_steps)
        print(f"pretraining: {pre_s:.0f} s", flush=True)
    flags = {
        "model.image_size": args.policy_image_size,
        "train.batch_size": args.policy_batch,
        "options.dense_stride": args.dense_stride,
        "model.fps_ratio": args.fps_ratio,
        "model.rotary_scale": args.rotary_scale,
    }
    policy_overrides = {
        **{key: value for key, value in flags.items() if value is not None},
        **dict(parse_override(o) for o in args.overrides),
    }
    for name, (kind, n) in kinds.items():
        out = args.work / f"policy-{name}"
        if (out / ROLLOUT_JSON).is_file():
            print(f"{name}: reusing {out / ROLLOUT_JSON}", flush=True)
            continue
        policy_data = data if n is None else demo_subset(args.work, raw_folder(args.work), n)
        record = {"demos": n or args.demos, "policy_overrides": policy_overrides, "budget_minutes": args.budget_minutes}
        if not (out / "config.yaml").is_file() or not any(out.glob("checkpoints/*")):
            lat = latents if kind == "with-latents" else None
            record["training"] = train_for_budget(
                policy_data, out, lat, 60 * args.budget_minutes, policy_overrides, steps=args.policy_steps
            )
        t0 = time.perf_counter()
        summary = roll_out(out, args.episodes, args.max_steps)
        record["rollout_s"] = time.perf_counter() - t0
        summary.save(out / ROLLOUT_JSON)
        (out / "benchmark.json").write_text(json.dumps(record, indent=2, default=str))
    report(args, info, pre_s)


ROLLOUT_JSON = "rollout.json"


def collected(work: Path) -> dict[str, dict]:
    """name -> {rollout, benchmark} of every policy under `work` that has been rolled out."""
    found = {}
    for folder in sorted(work.glob("policy-*")):
        if (folder / ROLLOUT_JSON).is_file():
            extra = folder / "benchmark.json"
            found[folder.name.removeprefix("policy-")] = {
                "rollout": json.loads((folder / ROLLOUT_JSON).read_text()),
                "benchmark": json.loads(extra.read_text()) if extra.is_file() else {},
            }
    return found


def data_efficiency(policies: dict[str, dict], demos: int) -> list[dict]:
    """Success against the number of demos of the no-latents policies, fewest demos first."""
    rows = []
    for name, p in policies.items():
        kind, n = parse_policy(name, demos)
        if kind == "no-latents":
            r = p["rollout"]
            rows.append(
                {
                    "demos": n or demos,
                    "policy": name,
                    "episodes": r["episodes"],
                    "success_rate": r["success_rate"],
                    "success_wilson_95": r["success_wilson_95"],
                }
            )
    return sorted(rows, key=lambda row: row["demos"])


def plot_data_efficiency(rows: list[dict], path: Path) -> Path:
    """Success (%) against demos with the 95 % Wilson interval as error bars."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.5, 3.2))
    ax = fig.add_subplot()
    x = [r["demos"] for r in rows]
    y = [100 * r["success_rate"] for r in rows]
    lo = [100 * (r["success_rate"] - r["success_wilson_95"][0]) for r in rows]
    hi = [100 * (r["success_wilson_95"][1] - r["success_rate"]) for r in rows]
    ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=4)
    ax.set_xlabel("scripted demos")
    ax.set_ylabel("success (%), 95 % Wilson")
    ax.set_ylim(0, 100)
    ax.set_xticks(x)
    ax.set_title(f"transfer-cube, no latents, {rows[0]['episodes']} unseen seeds each", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


def report(args: argparse.Namespace, info: dict, pre_s: float) -> None:
    """Print the table of every rolled-out policy in --work; write the JSON and the data-efficiency PNG."""
    from benchmarks._machine import machine_figures, machine_line

    policies = collected(args.work)
    print(
        f"\ntransfer-cube, {args.demos} demos recorded, {args.episodes} rollouts on seeds {DEFAULT_SEED}+ "
        f"(max {args.max_steps} control steps); {machine_line()}"
    )
    print(
        f"{'policy':16s} {'demos':>5s} {'steps':>6s} {'min':>5s} {'success':>8s} {'95% Wilson':>12s} "
        + " ".join(f"stage{k:d}" for k in range(5))
        + "  >=2"
    )
    for name, p in policies.items():
        r, b = p["rollout"], p["benchmark"]
        tr = b.get("training") or {}
        lo, hi = r["success_wilson_95"]
        print(
            f"{name:16s} {b.get('demos', '-')!s:>5s} {tr.get('steps', '-')!s:>6s} "
            f"{(tr['seconds'] / 60 if 'seconds' in tr else float('nan')):5.1f} {100 * r['success_rate']:7.0f}% "
            f"{f'{100 * lo:.0f}-{100 * hi:.0f}%':>12s} "
            + " ".join(f"{r['stages'].get(str(k), 0):6d}" for k in range(5))
            + f"  {100 * r['stage_at_least']['2']:.0f}%"
        )
    rows = data_efficiency(policies, args.demos)
    figures = {
        "setup": {
            **info,
            "pretrain_s": pre_s,
            "pretrain_steps": args.pretrain_steps,
            "threads": args.threads,
            "machine": machine_figures(),
            "rollout_seeds": [DEFAULT_SEED, DEFAULT_SEED + args.episodes - 1],
        },
        "policies": {
            name: {**p["benchmark"], "rollout": {k: v for k, v in p["rollout"].items() if k != "per_episode"}}
            for name, p in policies.items()
        },
        "data_efficiency": rows,
    }
    if len(rows) >= 2:
        png = plot_data_efficiency(rows, args.plot or args.work / "data_efficiency.png")
        figures["data_efficiency_png"] = str(png)
        print(f"data efficiency: {png}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2, default=str))
        print(f"figures: {args.json}")


if __name__ == "__main__":
    main()
