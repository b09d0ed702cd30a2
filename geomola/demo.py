"""`geomola demo`: the whole chain on a CPU, in-process, on an embedded default (the ALOHA sim).

Stages, each writing under DIR and reporting one figure:

1. record   scripted transfer-cube demonstrations in MuJoCo      DIR/raw/transfer-cube (success)
2. convert  `geomola convert aloha`                              DIR/data     (episodes, frames)
3. pretrain VAEs + motion latents, `tiny` preset                 DIR/pretrain (pointmap VAE error)
4. policy   latent-conditioned 3D diffusion policy, `tiny`       DIR/policy   (final loss)
5. inspect  codebook usage, task information, code -> motion     DIR/inspect  (perplexity)
6. evaluate offline next-keypose errors on the held-out episode  DIR/eval     (position error)
7. rollout  closed loop in the sim on unseen seeds               DIR/rollout  (success, stages)

`DIR/summary.json` lists every output and figure. The full version (25 demos, 5000 policy steps,
10 rollouts, under 10 minutes on a 2-core CPU) succeeds in most rollouts when the policy learns the
pose above the cube; in two of three measured runs it did not (one guess for every cube position,
benchmarks/RESULTS.md), and the rollouts failed. `quick=True` is the CI-sized version (tiny sizes, a
few optimiser steps: a smoke test of the chain, not of learning), and its rollout figure says so.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from geomola.errors import ConfigError

STAGE_DIRS = {
    "record": "raw",
    "convert": "data",
    "pretrain": "pretrain",
    "policy": "policy",
    "inspect": "inspect",
    "evaluate": "eval",
    "rollout": "rollout",
}
SUMMARY = "summary.json"


@dataclass(frozen=True)
class DemoScale:
    """Sizes of one demo run (episodes, image size, optimiser steps, rollouts)."""

    episodes: int
    size: tuple[int, int]
    vae_steps: int
    latent_steps: int
    policy_steps: int
    rollout_episodes: int
    rollout_max_steps: int
    batch_size: int = 8
    calib_frames: int = 64
    eval_windows: int = 8
    eval_steps: int = 5


QUICK = DemoScale(
    episodes=3,
    size=(64, 64),
    vae_steps=4,
    latent_steps=4,
    policy_steps=6,
    rollout_episodes=1,
    rollout_max_steps=60,
    batch_size=2,
    calib_frames=16,
    eval_windows=2,
    eval_steps=2,
)
# 25 demos and 5000 policy steps: the no-latents policy trained so on 25 demos succeeded in 17 of 20
# unseen rollouts (benchmarks/RESULTS.md); 10 demos give about 20 %. A transfer takes ~540 control steps.
FULL = DemoScale(
    episodes=25,
    size=(64, 64),
    vae_steps=100,
    latent_steps=200,
    policy_steps=5000,
    rollout_episodes=10,
    rollout_max_steps=600,
    calib_frames=128,
)


@dataclass
class StageResult:
    """One stage's output folder or file, its headline figure and its wall time."""

    name: str
    output: str
    figure: str
    seconds: float
    details: dict[str, Any] = field(default_factory=dict)


@dataclass
class DemoResult:
    """Every stage's result and the total wall time."""

    out: str
    quick: bool
    stages: list[StageResult] = field(default_factory=list)
    seconds: float = 0.0

    def save(self) -> Path:
        """Write DIR/summary.json atomically."""
        path = Path(self.out) / SUMMARY
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(asdict(self), indent=2, default=str))
        os.replace(tmp, path)
        return path


Log = Callable[[str], None]


def prepare_out(out: Path, overwrite: bool) -> None:
    """Create DIR; a DIR holding anything but an earlier demo is refused, an earlier demo needs overwrite."""
    if out.exists() and any(out.iterdir()):
        ours = {*STAGE_DIRS.values(), SUMMARY}
        foreign = sorted(p.name for p in out.iterdir() if p.name not in ours)
        if foreign:
            raise ConfigError(f"{out}: not empty and not a demo folder (holds {foreign[:5]}); choose another DIR")
        if not overwrite:
            raise ConfigError(f"{out}: holds an earlier demo; pass --overwrite to replace it")
        for name in ours:
            target = out / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    out.mkdir(parents=True, exist_ok=True)


# ----------------------------------------------------------------------------- stages
def raw_folder(out: Path) -> Path:
    """DIR/raw/transfer-cube: the converter names an episode's task after its folder."""
    return out / STAGE_DIRS["record"] / "transfer-cube"


def stage_record(out: Path, scale: DemoScale, seed: int, log: Log) -> StageResult:
    """Scripted transfer-cube demonstrations (failures left out)."""
    from geomola.sim.recorder import record

    raw = raw_folder(out)
    h, w = scale.size
    summary = record(
        raw,
        task="transfer-cube",
        episodes=scale.episodes,
        seed=seed,
        height=h,
        width=w,
        fps=25,
        on_episode=lambda r: log(f"  episode seed {r.seed}: best reward {r.max_reward}"),
    )
    if len(summary.written) < 2:
        raise ConfigError(f"{raw}: the scripted recorder succeeded on only {len(summary.written)} episodes")
    return StageResult(
        "record",
        str(raw),
        f"scripted success {summary.success_rate:.0%} ({len(summary.written)}/{len(summary.results)} episodes kept)",
        0.0,
        {"success_rate": summary.success_rate, "written": len(summary.written)},
    )


def stage_convert(out: Path, log: Log, show_progress: bool) -> StageResult:
    """`geomola convert aloha DIR/raw DIR/data` (calibration and instructions from the recorder)."""
    from geomola.pipelines.aloha import AlohaSource
    from geomola.pipelines.driver import ConvertOptions, convert

    raw, data = raw_folder(out), out / STAGE_DIRS["convert"]
    manifest = convert(AlohaSource(), raw, data, ConvertOptions(show_progress=show_progress))
    return StageResult(
        "convert",
        str(data),
        f"{manifest.num_episodes} episodes, {manifest.num_frames} frames at {manifest.fps:g} fps",
        0.0,
        {"episodes": manifest.num_episodes, "frames": manifest.num_frames},
    )


def stage_pretrain(out: Path, scale: DemoScale, log: Log) -> StageResult:
    """Tiny pretraining: RGB and pointmap VAEs, then the motion-latent model."""
    from geomola.runs.config import load_config
    from geomola.train.pretrain import run_pretrain

    data, run = out / STAGE_DIRS["convert"], out / STAGE_DIRS["pretrain"]
    cfg = load_config(
        "pretrain/tiny",
        None,
        {
            "train.steps": scale.latent_steps,
            "train.epochs": None,
            "train.ckpt_every": scale.latent_steps,
            "vae_train.steps": scale.vae_steps,
            "vae_train.ckpt_every": scale.vae_steps,
            "options.rgb_vae_steps": scale.vae_steps,
            "train.batch_size": scale.batch_size,
            "vae_train.batch_size": scale.batch_size,
            "options.calib_frames": scale.calib_frames,
            "options.eval_windows": scale.eval_windows,
            "options.eval_steps": scale.eval_steps,
        },
    )
    report = run_pretrain(cfg, data, run, log=log)
    vae = json.loads((run / "vae" / "metrics.json").read_text())
    pm = vae["pointmap"]["val"]["median_mm"]
    details = {"vae": vae, "latents": _jsonable(report.get("latents"))}
    return StageResult("pretrain", str(run), f"pointmap VAE median error {pm:.0f} mm (held out)", 0.0, details)


def stage_policy(out: Path, scale: DemoScale, log: Log) -> StageResult:
    """Tiny latent-conditioned policy on the converted demos and the pretraining run."""
    from geomola.runs.config import load_config
    from geomola.train.policy import run_train_policy

    data, run, pol = out / STAGE_DIRS["convert"], out / STAGE_DIRS["pretrain"], out / STAGE_DIRS["policy"]
    cfg = load_config(
        "policy/tiny",
        None,
        {
            "train.steps": scale.policy_steps,
            "train.epochs": None,
            "train.ckpt_every": scale.policy_steps,
            "train.batch_size": scale.batch_size,
        },
    )
    result = run_train_policy(cfg, data, pol, latents=run, log=log)
    loss = (result.get("train") or {}).get("loss")
    figure = f"trained {result['step']} steps" + (f", final training loss {loss:.3f}" if loss is not None else "")
    return StageResult("policy", str(pol), figure, 0.0, _jsonable(result))


def stage_inspect(out: Path, show_progress: bool) -> StageResult:
    """inspect-codes on every episode: usage, perplexity, code -> motion."""
    from geomola.eval.inspect_codes import inspect_codes

    data, run, folder = out / STAGE_DIRS["convert"], out / STAGE_DIRS["pretrain"], out / STAGE_DIRS["inspect"]
    ins = inspect_codes(data, run, json_path=folder / "report.json", plots_dir=folder, show_progress=show_progress)
    positions = ins.report.codebook.positions
    perp = ", ".join(f"{p.perplexity:.1f}" for p in positions)
    return StageResult(
        "inspect",
        str(folder),
        f"code perplexity per position {perp} (of {ins.report.run.num_codes})",
        0.0,
        {"plots": [str(p) for p in ins.plots]},
    )


def stage_evaluate(out: Path, show_progress: bool) -> StageResult:
    """Offline next-keypose errors on the run's held-out episodes."""
    import geomola
    from geomola.eval.offline import evaluate_offline, evaluation_samples, plot_trajectories
    from geomola.sim.rollout import load_policy

    data, pol, folder = out / STAGE_DIRS["convert"], out / STAGE_DIRS["policy"], out / STAGE_DIRS["evaluate"]
    policy = load_policy(pol)
    samples = evaluation_samples(policy, geomola.open_dataset(data), "val", show_progress)
    report = evaluate_offline(policy, samples, show_progress=show_progress)
    report.save_json(folder / "evaluation.json")
    plot_trajectories(report, folder / "trajectories.png")
    m = report.overall
    return StageResult(
        "evaluate",
        str(folder),
        f"next-keypose position error {m.position_error_cm:.1f} cm, "
        f"rotation {m.rotation_error_deg:.1f} deg, gripper {100 * m.gripper_accuracy:.0f} %",
        0.0,
        asdict(m),
    )


def stage_rollout(out: Path, scale: DemoScale, log: Log) -> StageResult:
    """Closed-loop episodes on seeds unseen in training, one video each."""
    from geomola.sim.rollout import DEFAULT_SEED, load_policy, policy_env_settings, rollout

    pol, folder = out / STAGE_DIRS["policy"], out / STAGE_DIRS["rollout"]
    policy = load_policy(pol)
    summary = rollout(
        policy,
        episodes=scale.rollout_episodes,
        seed=DEFAULT_SEED,
        max_steps=scale.rollout_max_steps,
        video_dir=folder,
        video_format="mp4",
        policy_name=str(pol),
        on_episode=lambda e: log(f"  seed {e.seed}: best reward {e.max_reward} in {e.steps} steps"),
        **policy_env_settings(policy),
    )
    summary.save(folder / "rollout.json")
    stages = " ".join(f"{k}:{v}" for k, v in summary.stages.items())
    smoke = " (smoke run: the policy is not trained to succeed)" if scale == QUICK else ""
    return StageResult(
        "rollout",
        str(folder),
        f"{summary.successes} of {len(summary.episodes)} rollouts succeeded{smoke}, best reward stages {stages}",
        0.0,
        summary.to_dict(),
    )


def _jsonable(value: Any) -> Any:
    """A JSON-safe copy (floats, lists, dicts, strings) of a stage's report."""
    return json.loads(json.dumps(value, default=str)) if value is not None else None


# ----------------------------------------------------------------------------- the chain
def run_demo(
    out: str | Path = "geomola-demo",
    quick: bool = False,
    seed: int = 0,
    overwrite: bool = False,
    log: Log = print,
    show_progress: bool = True,
    threads: int | None = None,
    on_stage: Callable[[StageResult], None] | None = None,
) -> DemoResult:
    """Run all seven stages into `out` and write its summary.json (see the module doc).

    `threads`: torch CPU threads (None: `default_threads()`, which leaves CPUs the load average shows
    busy to the other jobs: on a loaded 2-core machine two spinning OpenMP threads made a tiny VAE step
    20x slower, 11 s instead of 0.5 s).
    """
    import torch

    from geomola.runs.threads import set_threads

    set_threads(threads)
    out = Path(out)
    prepare_out(out, overwrite)
    scale = QUICK if quick else FULL
    torch.manual_seed(seed)
    stages: list[tuple[str, Callable[[], StageResult]]] = [
        ("record", lambda: stage_record(out, scale, seed, log)),
        ("convert", lambda: stage_convert(out, log, show_progress)),
        ("pretrain", lambda: stage_pretrain(out, scale, log)),
        ("policy", lambda: stage_policy(out, scale, log)),
        ("inspect", lambda: stage_inspect(out, show_progress)),
        ("evaluate", lambda: stage_evaluate(out, show_progress)),
        ("rollout", lambda: stage_rollout(out, scale, log)),
    ]
    result = DemoResult(out=str(out), quick=quick)
    t_all = time.perf_counter()
    for i, (name, run) in enumerate(stages, 1):
        log(f"[{i}/{len(stages)}] {name}")
        t0 = time.perf_counter()
        stage = run()
        stage.seconds = time.perf_counter() - t0
        result.stages.append(stage)
        result.seconds = time.perf_counter() - t_all
        result.save()
        if on_stage is not None:
            on_stage(stage)
    return result
