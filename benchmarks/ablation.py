"""The ablation on ALOHA sim transfer-cube (issue 15, item 4): what the motion latents and their two
future branches add to closed-loop success at 10 and 25 labelled demos.

    python benchmarks/ablation.py [--work DIR] [--video-demos 200] [--labelled 10,25] [--seeds 3]
                                  [--variants no-latents,full,no-rgb,no-pointmap] [--episodes 50]
                                  [--heldout 20] [--policy-steps 4000] [--pretrain-steps N] [--latent-steps 2000]
                                  [--jobs 2] [--threads 1] [--budget-minutes 100] [--size 64x64]
                                  [--max-steps 600] [--set KEY=VALUE ...] [--json FILE] [--plot FILE]
                                  [--report-only]

1. record `--video-demos` scripted demos (seeds 0, 1, ...; failures left out) and convert them: the
   pretraining videos (pretraining reads frames only), recorded in two halves at once (WORK/data and
   WORK/videos/data; pretraining reads both). The first N of them (seeds 0 .. N-1 when every scripted
   demo succeeds) are the labelled demos of the N-demo policies (`--labelled`);
2. record `--heldout` demos from seed 200000, disjoint from those and from the rollout seeds, for the
   offline next-keypose error;
3. pretrain `tiny`: one VAE stage (`--pretrain-steps` per VAE, WORK/pretrain-vae), then over those
   VAEs one latent model per variant (`--latent-steps` each): full (pointmap and RGB future branches,
   WORK/pretrain-full), no-rgb (`--branches pointmap`, WORK/pretrain-pointmap), no-pointmap
   (`--branches rgb`, WORK/pretrain-rgb); and, when asked for, the full model on other frame windows
   (issue 15, item 2): full-stride1 (`options.stride=1`, w consecutive frames as the paper) and
   full-keypose (`options.future=keypose`, the future spread up to the next keypose), and full-pastdrop
   (`model.diffusion.past_dropout=0.5`: the past hidden from the future predictor on half the training
   samples) and full-nopast (`past_dropout=1`: on all of them), and full-hidecur
   (`model.diffusion.hide_current=true`: the current frame never shown to it), outside the ordering;
4. train the `tiny` policy for every labelled N, variant and training seed (`train.seed` 0 .. `--seeds`
   - 1) for `--policy-steps` steps on all N demos (no validation split): no-latents conditions on the
   instruction (condition `language`, the 3D Diffuser Actor baseline), the others on the codes of their
   pretraining run (condition `latents`);
5. evaluate each policy offline on the held-out demos (next-keypose position error) and roll it out on
   `--episodes` unseen seeds from 100000 (never recorded).

It prints, per (N, variant), the success mean over seeds with the 95 % Wilson interval of the pooled
count (seeds x episodes), the per-seed successes, the held-out position error (median/p90 cm overall,
at keypose index 1 -- the pose above the cube -- and there for the right arm) and the training time;
then whether the paper's ordering full >= w/o RGB >= w/o pointmap >= no latents holds at each N, and
full - no latents with Newcombe's 95 % interval (the goal: at least 10 points at 10 demos). All of it
goes to `--json` (default WORK/ablation.json), the bars to `--plot` (default WORK/ablation.png).

Stages run in `--jobs` processes at once (one per core), each on `--threads` torch threads with
OpenMP's passive wait (unless the shell sets OMP_WAIT_POLICY), each as soon as what it needs exists:
the no-latents policies train beside the pretraining. Each stage's output in --work is reused (rerun
the same command after an interruption; an interrupted policy training starts again, so its cosine
decay spans the run); each job's log is WORK/logs/NAME.log. After each policy the script prints the
estimated total time against `--budget-minutes`.
"""

from __future__ import annotations

import os
import sys

# run as a script, this folder comes first on sys.path: put the repository there instead (as aloha_sim.py)
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]
sys.path.insert(0, os.path.dirname(_HERE))

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import shutil  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Iterable, Sequence  # noqa: E402
from contextlib import redirect_stderr, redirect_stdout  # noqa: E402
from dataclasses import asdict, dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

from benchmarks import _ablation_report as rep  # noqa: E402

ROLLOUT_SEED = 100_000  # geomola.sim.rollout.DEFAULT_SEED, the seeds aloha_sim.py rolls out on
HELDOUT_SEED = 200_000  # held-out demos: disjoint from the recorded demos (0 ..) and the rollouts (100000 ..)
BOTH = ("pointmap", "rgb")
# the other full variants' changes to the tiny preset: its windows (w = 2 past and 2 future frames at
# stride 4), or the past hidden from the future predictor on half or on all of the training samples, or
# its current frame always hidden (the codes carry it)
VARIANT_OPTIONS = {
    "full-stride1": {"options.stride": 1},
    "full-keypose": {"options.future": "keypose"},
    "full-pastdrop": {"model.diffusion.past_dropout": 0.5},
    "full-nopast": {"model.diffusion.past_dropout": 1.0},
    "full-hidecur": {"model.diffusion.hide_current": True},
}
BRANCHES = {"full": BOTH, "no-rgb": ("pointmap",), "no-pointmap": ("rgb",), **{v: BOTH for v in VARIANT_OPTIONS}}
PRETRAIN_RUN = {
    "full": "pretrain-full",
    "no-rgb": "pretrain-pointmap",
    "no-pointmap": "pretrain-rgb",
    **{v: f"pretrain-{v}" for v in VARIANT_OPTIONS},
}
RECORDINGS = ("record", "record-videos", "heldout")
TRAINING_JSON, HELDOUT_JSON, ROLLOUT_JSON = "training.json", "heldout.json", "rollout.json"


@dataclass(frozen=True)
class Settings:
    """What every job needs to know (picklable: it goes to the worker processes)."""

    work: Path
    video_demos: int
    labelled: tuple[int, ...]
    seeds: int
    variants: tuple[str, ...]
    episodes: int
    heldout: int
    policy_steps: int
    pretrain_steps: int | None  # steps per VAE (None: the tiny preset's, 200 RGB and 1500 pointmap)
    size: tuple[int, int]
    max_steps: int
    threads: int
    overrides: dict[str, Any] = field(default_factory=dict)
    latent_steps: int | None = None  # steps per latent model (None: pretrain_steps)


@dataclass(frozen=True)
class Task:
    """One job: a kind (record, subset, vae, latents, policy), the jobs it needs first, its order (lower
    first); `demos` is the recording's attempts or the policy's labelled demos, `seed` the recording's
    first seed or the policy's training seed."""

    name: str
    kind: str
    deps: tuple[str, ...] = ()
    priority: int = 0
    demos: int = 0
    variant: str = ""
    seed: int = 0


def policy_dir(s: Settings, demos: int, variant: str, seed: int) -> Path:
    """WORK/policy-N-VARIANT-sSEED: the policy, its training figures, held-out error and rollouts."""
    return s.work / f"policy-{demos}-{variant}-s{seed}"


def video_parts(s: Settings) -> list[tuple[str, int, int]]:
    """(job, first seed, demos) of the video recordings: two halves, recorded at once; the first holds
    the labelled demos (WORK/raw, WORK/data, as aloha_sim.py), the second lies in WORK/videos."""
    first = min(s.video_demos, max(max(s.labelled), math.ceil(s.video_demos / 2)))
    return [("record", 0, first)] + ([("record-videos", first, s.video_demos - first)] * (s.video_demos > first))


def record_folder(s: Settings, name: str) -> Path:
    """Where a recording job writes raw/ and data/."""
    return {"record": s.work, "record-videos": s.work / "videos", "heldout": s.work / "heldout"}[name]


def pretrain_data(s: Settings) -> list[Path]:
    """The converted datasets the pretraining reads (the frames of every video demo)."""
    return [record_folder(s, name) / "data" for name, _, _ in video_parts(s)]


def plan(s: Settings) -> list[Task]:
    """Every job of the experiment: the recordings, the pretraining chain (the longest path), then the
    policies seed by seed, so that every cell has a result early."""
    videos = video_parts(s)
    tasks = [Task(name, "record", (), 0, demos=n, seed=first) for name, first, n in videos]
    tasks.append(Task("heldout", "record", (), 1, demos=s.heldout, seed=HELDOUT_SEED))
    tasks += [Task(f"subset-{n}", "subset", ("record",), 2, demos=n) for n in s.labelled]
    latent_variants = [v for v in s.variants if v != "no-latents"]
    if latent_variants:
        tasks.append(Task("vae", "vae", tuple(name for name, _, _ in videos), 3))
        # the first latent run encodes every frame through the shared VAEs; the others link its cache
        first = PRETRAIN_RUN[latent_variants[0]]
        tasks += [
            Task(PRETRAIN_RUN[v], "latents", ("vae",) if PRETRAIN_RUN[v] == first else ("vae", first), 4, variant=v)
            for v in latent_variants
        ]
    for seed in range(s.seeds):
        for n in s.labelled:
            for v in s.variants:
                deps = (f"subset-{n}", "heldout") + (() if v == "no-latents" else (PRETRAIN_RUN[v],))
                tasks.append(Task(policy_dir(s, n, v, seed).name, "policy", deps, 5 + seed, n, v, seed))
    return tasks


def is_done(t: Task, s: Settings) -> bool:
    """Whether the job's output is already in WORK (so it is not run again)."""
    w = s.work
    done = {
        "record": lambda: (record_folder(s, t.name) / "data" / "manifest.json").is_file(),
        "subset": lambda: (w / f"data-{t.demos}" / "manifest.json").is_file(),
        "vae": lambda: (w / "pretrain-vae" / "vae" / "metrics.json").is_file(),
        "latents": lambda: (w / t.name / "latents" / "eval.json").is_file(),
        "policy": lambda: all(
            (policy_dir(s, t.demos, t.variant, t.seed) / f).is_file()
            for f in (TRAINING_JSON, HELDOUT_JSON, ROLLOUT_JSON)
        ),
    }
    return done[t.kind]()


def runnable(pending: Iterable[Task], finished: set[str]) -> list[Task]:
    """The pending jobs whose dependencies have all finished, in priority order (then plan order)."""
    return sorted((t for t in pending if all(d in finished for d in t.deps)), key=lambda t: t.priority)


def blocked(pending: Iterable[Task], failed: set[str]) -> list[Task]:
    """The pending jobs that wait on a failed one."""
    return [t for t in pending if any(d in failed for d in t.deps)]


def estimate_total_s(elapsed_s: float, remaining: Sequence[float], jobs: int) -> float:
    """Elapsed time plus the expected durations of the jobs left, shared among `jobs` processes."""
    return elapsed_s + sum(remaining) / max(1, jobs)


# ------------------------------------------------------------------------------------------ the jobs
def _write_json(path: Path, data: dict) -> None:
    """Write JSON atomically (a job interrupted mid-write leaves no half file that looks done)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str))
    tmp.replace(path)


def _record(t: Task, s: Settings) -> dict:
    from benchmarks.aloha_sim import record_and_convert

    _, info = record_and_convert(record_folder(s, t.name), t.demos, s.size, seed=t.seed)
    return {**info, "first_seed": t.seed, "attempts": t.demos}


def _subset(t: Task, s: Settings) -> dict:
    from benchmarks.aloha_sim import demo_subset, raw_folder

    recorded = len(list(raw_folder(s.work).glob("episode_*.hdf5")))
    if recorded < t.demos:
        raise ValueError(f"{raw_folder(s.work)}: {recorded} successful demos recorded, fewer than --labelled {t.demos}")
    demo_subset(s.work, raw_folder(s.work), t.demos)
    return {"demos": t.demos}


def _pretrain_config(s: Settings, extra: dict) -> Any:
    from benchmarks.aloha_sim import pretrain_overrides
    from geomola.runs.config import load_config

    steps = {} if s.latent_steps is None else {"train.steps": s.latent_steps, "train.ckpt_every": s.latent_steps}
    return load_config("pretrain/tiny", None, {**pretrain_overrides(s.pretrain_steps), **steps, **extra})


def _vae(t: Task, s: Settings) -> dict:
    from geomola.train.pretrain import run_pretrain

    run = s.work / "pretrain-vae"
    report = run_pretrain(_pretrain_config(s, {}), pretrain_data(s), run, stage="vae", resume=run.exists(), log=_log)
    return {"vae": report.get("vae")}


def latents_config(s: Settings, variant: str) -> Any:
    """The pretraining config of a variant's latent model: the shared VAEs, its branches and windows."""
    extra = {
        "options.vae_run": str(s.work / "pretrain-vae"),
        "model.branches": list(BRANCHES[variant]),
        **VARIANT_OPTIONS.get(variant, {}),
    }
    return _pretrain_config(s, extra)


def link_latent_cache(s: Settings, run: Path, branches: Sequence[str]) -> Path | None:
    """Hard-link a finished latent run's cache (every frame encoded by the shared VAEs) into `run`, so it
    is not encoded again; returns the run it came from, None when no finished run holds these branches."""
    from geomola.runs.layout import CACHE_DIR as CACHE  # RUN/latent_cache/<branch>.npy and index.json

    if (run / CACHE / "index.json").is_file():
        return None
    for other in sorted(set(PRETRAIN_RUN.values())):
        src = s.work / other / CACHE
        meta = src / "index.json"
        if other == run.name or not meta.is_file():
            continue
        if not set(branches) <= set(json.loads(meta.read_text()).get("branches", [])):
            continue
        (run / CACHE).mkdir(parents=True, exist_ok=True)
        for b in branches:
            os.link(src / f"{b}.npy", run / CACHE / f"{b}.npy")
        os.link(meta, run / CACHE / "index.json")
        return s.work / other
    return None


def _latents(t: Task, s: Settings) -> dict:
    from geomola.train.pretrain import run_pretrain

    run = s.work / t.name
    resume = run.exists()
    source = link_latent_cache(s, run, BRANCHES[t.variant])
    if source is not None:
        _log(f"latent cache: linked from {source}")
    report = run_pretrain(latents_config(s, t.variant), pretrain_data(s), run, stage="latents", resume=resume, log=_log)
    return {"latents": report.get("latents")}


def heldout_errors(out: Path, heldout_data: Path) -> dict:
    """The policy's next-keypose errors on every held-out episode: its summary and (index, arm, cm) rows."""
    from geomola.data.dataset import open_dataset
    from geomola.eval.offline import evaluate_offline, evaluation_samples
    from geomola.eval.policy_api import Policy

    policy = Policy.load(out, device="cpu")
    ds = open_dataset(heldout_data)
    report = evaluate_offline(policy, evaluation_samples(policy, ds, "all", show_progress=False), show_progress=False)
    summary = report.to_dict()
    summary["errors"] = [[r["keypose_index"], r["arm"], r["position_cm"]] for r in report.rows]
    return summary


def _policy(t: Task, s: Settings) -> dict:
    from benchmarks.aloha_sim import roll_out, train_for_budget

    out = policy_dir(s, t.demos, t.variant, t.seed)
    result: dict[str, Any] = {}
    if not (out / TRAINING_JSON).is_file():
        shutil.rmtree(out, ignore_errors=True)  # an interrupted run: start again, its cosine spans the whole run
        latents = None if t.variant == "no-latents" else s.work / PRETRAIN_RUN[t.variant]
        overrides = {**s.overrides, "train.seed": t.seed, "data.val_episodes": 0}
        data = s.work / f"data-{t.demos}"
        training = train_for_budget(data, out, latents, 0.0, overrides, steps=s.policy_steps, log=_log)
        _write_json(out / TRAINING_JSON, {**training, "demos": t.demos, "variant": t.variant, "seed": t.seed})
        result["training"] = training
    if not (out / HELDOUT_JSON).is_file():
        t0 = time.perf_counter()
        errors = heldout_errors(out, record_folder(s, "heldout") / "data")
        _write_json(out / HELDOUT_JSON, {**errors, "seconds": time.perf_counter() - t0})
    if not (out / ROLLOUT_JSON).is_file():
        summary = roll_out(out, s.episodes, s.max_steps)
        summary.save(out / ROLLOUT_JSON)
        result["successes"] = f"{summary.successes}/{len(summary.episodes)}"
    return result


JOBS: dict[str, Callable[[Task, Settings], dict]] = {
    "record": _record,
    "subset": _subset,
    "vae": _vae,
    "latents": _latents,
    "policy": _policy,
}


def _log(message: str) -> None:
    print(message, flush=True)


def _init_worker(threads: int) -> None:
    """Each job process: `threads` torch threads (OpenMP's wait policy came with the environment)."""
    from geomola.runs.threads import set_threads

    set_threads(threads)


def run_job(t: Task, s: Settings) -> dict:
    """Run one job in this (worker) process, its output into WORK/logs/NAME.log; its seconds are kept
    in WORK/logs/NAME.json for the report."""
    logs = s.work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(logs / f"{t.name}.log", "a") as fh, redirect_stdout(fh), redirect_stderr(fh):
        from benchmarks._machine import machine_line

        print(machine_line(), flush=True)
        result = JOBS[t.kind](t, s)
    seconds = time.perf_counter() - t0
    _write_json(logs / f"{t.name}.json", {"seconds": seconds, "kind": t.kind, "result": result})
    return {"seconds": seconds, **result}


def run_all(tasks: list[Task], s: Settings, jobs: int, budget_minutes: float | None) -> list[str]:
    """Run the jobs not done yet, `jobs` at a time, each in a fresh process; the names of those that failed."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    pending = {t.name: t for t in tasks if not is_done(t, s)}
    finished = {t.name for t in tasks} - set(pending)
    failed: set[str] = set()
    spent: dict[str, list[float]] = {}  # kind -> seconds of this session's jobs
    n_policies = sum(t.kind == "policy" for t in tasks)
    t_start = time.perf_counter()
    if finished:
        print(f"reusing {len(finished)} finished jobs of {s.work}", flush=True)
    pool = ProcessPoolExecutor(
        max_workers=jobs,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_worker,
        initargs=(s.threads,),
        max_tasks_per_child=1,
    )
    running: dict[Any, Task] = {}
    with pool:
        while pending or running:
            for t in blocked(pending.values(), failed):
                print(f"skipped {t.name}: it needs a failed job", flush=True)
                failed.add(t.name)
                del pending[t.name]
            for t in runnable(pending.values(), finished)[: jobs - len(running)]:
                running[pool.submit(run_job, t, s)] = t
                del pending[t.name]
                print(f"started {t.name} (log {s.work / 'logs' / (t.name + '.log')})", flush=True)
            if not running:
                break
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                t = running.pop(future)
                try:
                    result = future.result()
                except Exception as exc:  # noqa: BLE001 - one job's failure must not stop the others
                    failed.add(t.name)
                    print(f"FAILED {t.name}: {type(exc).__name__}: {exc} (log {s.work / 'logs'})", flush=True)
                    continue
                finished.add(t.name)
                spent.setdefault(t.kind, []).append(result["seconds"])
                extra = f", {result['successes']} successes" if "successes" in result else ""
                print(f"finished {t.name} in {result['seconds']:.0f} s{extra}", flush=True)
                if t.kind == "policy":
                    _print_estimate(t_start, pending, running, spent, jobs, n_policies, finished, budget_minutes)
    return sorted(failed)


def _print_estimate(
    t_start: float,
    pending: dict[str, Task],
    running: dict[Any, Task],
    spent: dict[str, list[float]],
    jobs: int,
    n_policies: int,
    finished: set[str],
    budget_minutes: float | None,
) -> None:
    """The estimated total time of this session from the mean duration of each kind of job so far."""
    left = list(pending.values()) + list(running.values())
    mean = {kind: sum(v) / len(v) for kind, v in spent.items()}
    remaining = [mean.get(t.kind, mean.get("policy", 0.0)) for t in left]
    total = estimate_total_s(time.perf_counter() - t_start, remaining, jobs) / 60
    done = n_policies - sum(t.kind == "policy" for t in left)
    line = f"progress: {done}/{n_policies} policies, about {total:.0f} min in all"
    if budget_minutes:
        line += f" (budget {budget_minutes:.0f} min{': OVER, lower --policy-steps, --episodes or --seeds' if total > budget_minutes else ''})"
    print(line, flush=True)


# ------------------------------------------------------------------------------------------ the report
def _read(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def collect_cells(s: Settings) -> list[dict]:
    """Every (labelled N, variant) cell of the grid from the policies in WORK that have been rolled out."""
    cells = []
    for n in s.labelled:
        for v in s.variants:
            runs = []
            for seed in range(s.seeds):
                out = policy_dir(s, n, v, seed)
                rollout, training, heldout = (_read(out / f) for f in (ROLLOUT_JSON, TRAINING_JSON, HELDOUT_JSON))
                if rollout is None:
                    continue
                runs.append(
                    {
                        "seed": seed,
                        "successes": rollout["successes"],
                        "episodes": rollout["episodes"],
                        "train_seconds": (training or {}).get("seconds"),
                        "steps": (training or {}).get("steps"),
                        "heldout_errors": (heldout or {}).get("errors", []),
                    }
                )
            if runs:
                cells.append(rep.aggregate_cell(n, v, runs))
    return cells


def _job_seconds(s: Settings) -> dict[str, float]:
    """Seconds of every non-policy job, from WORK/logs/NAME.json (the session that ran it)."""
    out = {}
    for path in sorted((s.work / "logs").glob("*.json")):
        data = json.loads(path.read_text())
        if data.get("kind") != "policy":
            out[path.stem] = data["seconds"]
    return out


def report(s: Settings, json_path: Path, plot_path: Path, wall_s: float) -> dict:
    """Print the table and the ordering checks; write the JSON and the bar chart; return the figures."""
    from benchmarks._machine import machine_figures, machine_line

    cells = collect_cells(s)
    from benchmarks.aloha_sim import raw_folder

    heldout_eps = len(list(raw_folder(record_folder(s, "heldout")).glob("episode_*.hdf5")))
    print(
        f"\ntransfer-cube ablation: pretraining on {s.video_demos} demo videos; policies on the first "
        f"{', '.join(map(str, s.labelled))} demos, {s.policy_steps} steps, training seeds 0-{s.seeds - 1}; "
        f"{s.episodes} rollouts each on seeds {ROLLOUT_SEED}+ (max {s.max_steps} control steps); "
        f"held-out error on {heldout_eps} demos from seed {HELDOUT_SEED}"
    )
    print(machine_line())
    for line in rep.table_lines(cells):
        print(line)
    checks = [rep.ordering(cells, n) for n in s.labelled]
    print()
    for check in checks:
        for line in rep.ordering_lines(check):
            print(line)
    goal = rep.goal_demos(s.labelled)
    figures = {
        "setup": {
            **{k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(s).items()},
            "rollout_seeds": [ROLLOUT_SEED, ROLLOUT_SEED + s.episodes - 1],
            "heldout_seeds_from": HELDOUT_SEED,
            "heldout_episodes": heldout_eps,
            "recordings": {name: _read(s.work / "logs" / f"{name}.json") for name in RECORDINGS},
            "job_seconds": _job_seconds(s),
            "wall_s_this_session": wall_s,
            "machine": machine_figures(),
        },
        "cells": cells,
        "ordering": {str(c["demos"]): c for c in checks},
        "goal": {"demos": goal, **(next(c for c in checks if c["demos"] == goal)["full_minus_no_latents"] or {})},
    }
    if cells:
        title = f"transfer-cube, {s.seeds} training seeds x {s.episodes} unseen rollouts per bar"
        figures["plot"] = str(rep.plot_bars(cells, plot_path, title))
        print(f"bar chart: {plot_path}")
    _write_json(json_path, figures)
    print(f"figures: {json_path}")
    return figures


def parse_args(argv: Sequence[str] | None = None) -> tuple[argparse.Namespace, Settings]:
    """The flags, checked, and the Settings they make."""
    from geomola.cli.options import parse_size
    from geomola.runs.config import parse_override

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/geomola-ablation"))
    ap.add_argument("--video-demos", type=int, default=200, help="scripted demos recorded for the pretraining videos")
    ap.add_argument("--labelled", default="10,25", help="labelled demos per policy, comma-separated (the first N)")
    ap.add_argument("--seeds", type=int, default=3, help="policy training seeds 0 .. N-1 per cell")
    ap.add_argument(
        "--variants", default="no-latents,full,no-rgb,no-pointmap", help=f"any of {', '.join(rep.ALL_VARIANTS)}"
    )
    ap.add_argument("--episodes", type=int, default=50, help="rollouts per policy (seeds from 100000)")
    ap.add_argument("--heldout", type=int, default=20, help="held-out demos (seeds from 200000) for the offline error")
    ap.add_argument("--policy-steps", type=int, default=4000, help="optimiser steps of every policy")
    ap.add_argument(
        "--pretrain-steps",
        type=int,
        default=None,
        help="steps per VAE (default: the tiny preset's, 200 RGB, 1500 pointmap)",
    )
    ap.add_argument("--latent-steps", type=int, default=2000, help="steps per latent model (the tiny preset's)")
    ap.add_argument("--jobs", type=int, default=2, help="jobs at once (one per core)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per job")
    ap.add_argument("--budget-minutes", type=float, default=100.0, help="warn when the estimated total exceeds it")
    ap.add_argument("--size", default="64x64", help="recorded image size HxW")
    ap.add_argument("--max-steps", type=int, default=600, help="control steps per rollout episode")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="policy override")
    ap.add_argument("--json", type=Path, help="figures (default WORK/ablation.json)")
    ap.add_argument("--plot", type=Path, help="bar chart PNG (default WORK/ablation.png)")
    ap.add_argument("--report-only", action="store_true", help="train nothing: report what WORK holds")
    args = ap.parse_args(argv)
    try:
        labelled = tuple(sorted({int(x) for x in args.labelled.split(",") if x.strip()}))
    except ValueError:
        ap.error(f"--labelled: comma-separated numbers, got {args.labelled!r}")
    variants = tuple(v.strip() for v in args.variants.split(",") if v.strip())
    bad = [v for v in variants if v not in rep.ALL_VARIANTS]
    if bad or not variants:
        ap.error(f"--variants: {', '.join(bad) or 'none given'}; choose from {', '.join(rep.ALL_VARIANTS)}")
    if not labelled or labelled[0] < 1 or labelled[-1] > args.video_demos:
        ap.error(f"--labelled: each N must be in 1..--video-demos ({args.video_demos}), got {args.labelled!r}")
    for name in ("video_demos", "seeds", "episodes", "heldout", "policy_steps", "pretrain_steps", "jobs", "threads"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')}: must be at least 1")
    if args.latent_steps < 1:
        ap.error("--latent-steps: must be at least 1")
    if args.video_demos > ROLLOUT_SEED or args.heldout > 100_000:
        ap.error("--video-demos and --heldout must stay below 100000 (the rollout and held-out seeds follow)")
    try:
        overrides = dict(parse_override(o) for o in args.overrides)
    except Exception as exc:  # noqa: BLE001 - the parser's own message names the bad override
        ap.error(f"--set: {exc}")
    settings = Settings(
        work=args.work.resolve(),
        video_demos=args.video_demos,
        labelled=labelled,
        seeds=args.seeds,
        variants=variants,
        episodes=args.episodes,
        heldout=args.heldout,
        policy_steps=args.policy_steps,
        pretrain_steps=args.pretrain_steps,
        size=parse_size(args.size),
        max_steps=args.max_steps,
        threads=args.threads,
        overrides=overrides,
        latent_steps=args.latent_steps,
    )
    return args, settings


def main(argv: Sequence[str] | None = None) -> int:
    """Run (or resume) the ablation and print its figures; 1 when a job failed."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch starts, here and in every job
    args, s = parse_args(argv)
    os.environ["OMP_NUM_THREADS"] = str(s.threads)  # the jobs' OpenMP pools
    from benchmarks._machine import machine_line
    from geomola.runs.threads import set_threads

    set_threads(s.threads)
    print(machine_line(), flush=True)
    s.work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    failed = [] if args.report_only else run_all(plan(s), s, args.jobs, args.budget_minutes)
    wall = time.perf_counter() - t0
    report(s, args.json or s.work / "ablation.json", args.plot or s.work / "ablation.png", wall)
    print(f"wall time {wall / 60:.1f} min, {args.jobs} job{'s' if args.jobs > 1 else ''} at once")
    if failed:
        print(f"{len(failed)} jobs failed or were skipped: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
