"""`geomola rollout aloha-sim`: closed-loop success of a trained policy in the ALOHA simulation."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Optional

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from geomola.cli.console import console
from geomola.cli.options import Sampler, SimTask, Threads, apply_threads, parse_size

app = typer.Typer(help="Closed-loop rollouts in simulation.", no_args_is_help=True)


@app.callback()
def _group() -> None:
    """Closed-loop rollouts (a group, so that `aloha-sim` stays a sub-command)."""


def summary_table(summary, title: str | None = None) -> Table:
    """A rich table of a RolloutSummary: success rate, episodes per best reward stage, stage >= 2."""
    n = len(summary.episodes)
    table = Table(title=title or f"{summary.task}: {n} episodes, at most {summary.max_steps} control steps each")
    table.add_column("policy", justify="left")
    table.add_column("success", justify="right")
    for k in summary.stages:
        table.add_column(f"stage {k}", justify="right")
    table.add_column("stage >= 2", justify="right")
    table.add_column("s / episode", justify="right")
    add_summary_row(table, summary)
    return table


def add_summary_row(table: Table, summary, name: str | None = None) -> None:
    """Append one summary's row to a table made by `summary_table`."""
    n = max(1, len(summary.episodes))
    table.add_row(
        name or summary.policy,
        f"{100 * summary.success_rate:.0f} %",
        *(str(v) for v in summary.stages.values()),
        f"{100 * summary.at_least(2):.0f} %",
        f"{summary.seconds / n:.1f}",
    )


@app.command("aloha-sim")
def rollout_aloha_sim(
    policy: Annotated[Path, typer.Option("--policy", help="policy run folder (geomola train-policy --out)")],
    task: Annotated[SimTask, typer.Option(help="transfer-cube or insertion")] = "transfer-cube",
    episodes: Annotated[int, typer.Option(help="episodes (seeds seed, seed+1, ...)")] = 10,
    seed: Annotated[
        int, typer.Option(help="seed of the first episode; keep it away from the recorded demos' seeds")
    ] = 100_000,
    max_steps: Annotated[int, typer.Option(help="control steps (50 Hz) per episode")] = 600,
    camera: Annotated[str, typer.Option(help="camera to render (default: the policy's)")] = None,
    size: Annotated[str, typer.Option(help="render size HxW (default: the policy's training camera size)")] = None,
    video: Annotated[Path, typer.Option("--video", help="folder for one video per episode")] = None,
    video_format: Annotated[Literal["mp4", "gif"], typer.Option(help="mp4 or gif")] = "mp4",
    json_path: Annotated[Path, typer.Option("--json", help="JSON report (default POLICY/rollout-TASK.json)")] = None,
    sampler: Annotated[Optional[Sampler], typer.Option(help="ddpm or ddim (default: the run's)")] = None,
    sample_steps: Annotated[int, typer.Option(help="denoising steps per action (default: the run's)")] = None,
    gripper_threshold: Annotated[
        float, typer.Option(help="predicted gripper above it is commanded open, else closed")
    ] = 0.5,
    settle_steps: Annotated[
        int,
        typer.Option(help="control steps to wait, at most, for the arms to arrive at each predicted pose (0: none)"),
    ] = 40,
    threads: Threads = None,
) -> None:
    """Roll a policy out in closed loop; print success and reward stages (0-4). Example:
    geomola rollout aloha-sim --policy runs/policy --episodes 50 --video runs/videos"""
    from geomola.sim.rollout import Execution, load_policy, policy_env_settings, rollout

    render_size = parse_size(size, "--size")  # a usage mistake before anything runs
    apply_threads(threads)
    execution = Execution(gripper_threshold=gripper_threshold, settle_max_steps=settle_steps)
    pol = load_policy(policy, sampler=sampler, steps=sample_steps)
    settings = policy_env_settings(pol)
    if camera is not None:
        settings["camera"] = camera
    if render_size is not None:
        settings["height"], settings["width"] = render_size
    with Progress(
        TextColumn("[bold]rollout {task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("ok {task.fields[ok]}"),
        TimeRemainingColumn(),
        console=console,
        disable=not console.is_terminal,
    ) as progress:
        bar = progress.add_task(task, total=episodes, ok=0)
        n_ok = 0

        def tick(outcome) -> None:
            nonlocal n_ok
            n_ok += int(outcome.success)
            progress.update(bar, advance=1, ok=n_ok)

        summary = rollout(
            pol,
            task=task,
            episodes=episodes,
            seed=seed,
            max_steps=max_steps,
            video_dir=video,
            video_format=video_format,
            policy_name=str(policy),
            on_episode=tick,
            execution=execution,
            **settings,
        )
    console.print(summary_table(summary))
    out = summary.save(json_path or Path(policy) / f"rollout-{task}.json")
    console.print(f"report: {out}" + (f"; videos: {video}" if video else ""))


def register(main_app: typer.Typer) -> None:
    """Mount `geomola rollout ...` on the main app."""
    main_app.add_typer(app, name="rollout")
