"""`geomola evaluate --policy POLICY --data OUT`: offline action metrics per task, per keypose index and overall."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from geomola.cli.console import console
from geomola.cli.options import Sampler, Split, Threads, apply_threads


def _row(name: str, m) -> list[str]:
    """Table cells of one Metrics."""
    return [
        name,
        str(m.n),
        f"{m.position_error_cm:.2f}",
        f"{m.position_error_cm_median:.2f}",
        f"{m.rotation_error_deg:.2f}",
        f"{100 * m.gripper_accuracy:.1f} %",
        f"{100 * m.within_1cm_5deg:.1f} %",
        f"{m.trajectory_position_error_cm:.2f}",
    ]


def print_report(report, title: str) -> None:
    """A rich table: one row per task and one overall."""
    table = Table(title=title)
    for col in (
        "task",
        "keyposes",
        "pos err (cm)",
        "median (cm)",
        "rot err (deg)",
        "gripper acc",
        "within 1 cm & 5 deg",
        "traj err (cm)",
    ):
        table.add_column(col, justify="left" if col == "task" else "right")
    for task, m in report.per_task.items():
        table.add_row(*_row(task, m))
    table.add_row(*_row("overall", report.overall), style="bold")
    console.print(table)


def print_keypose_table(report) -> None:
    """A rich table of the position error per keypose index (median and p90 show the step a policy misses)."""
    table = Table(title="next-keypose position error per keypose index")
    for col in ("keypose index", "keyposes", "median (cm)", "p90 (cm)", "mean (cm)", "rot err (deg)", "gripper acc"):
        table.add_column(col, justify="right")
    for index, m in report.per_keypose.items():
        table.add_row(
            str(index),
            str(m.n),
            f"{m.position_error_cm_median:.2f}",
            f"{m.position_error_cm_p90:.2f}",
            f"{m.position_error_cm:.2f}",
            f"{m.rotation_error_deg:.2f}",
            f"{100 * m.gripper_accuracy:.1f} %",
        )
    console.print(table)


def evaluate(
    policy: Path = typer.Option(..., "--policy", help="policy run folder (from train-policy)"),
    data: Path = typer.Option(..., "--data", help="converted dataset folder"),
    episodes: Split = typer.Option("val", "--episodes", help="val, train (the run's own split) or all"),
    sampler: Optional[Sampler] = typer.Option(None, "--sampler", help="ddpm or ddim (default: the run's, ddim)"),
    sample_steps: int = typer.Option(
        None, "--sample-steps", help="denoising steps (default: 10 for ddim, all for ddpm)"
    ),
    batch_size: int = typer.Option(16, "--batch-size", help="samples per forward pass"),
    out: Path = typer.Option(
        None, "--out", help="folder for evaluation.json and trajectories.png (default: POLICY/eval)"
    ),
    seed: int = typer.Option(0, "--seed", help="seed of the sampling noise"),
    device: str = typer.Option(None, "--device", help="cpu or cuda (default: cuda when available)"),
    threads: Threads = None,
) -> None:
    """Offline metrics of a trained policy. Example: geomola evaluate --policy runs/policy --data out/open_drawer"""
    import geomola
    from geomola.eval.offline import evaluate_offline, evaluation_samples, plot_trajectories
    from geomola.eval.policy_api import Policy

    apply_threads(threads)
    pol = Policy.load(policy, device=device, sampler=sampler, steps=sample_steps, seed=seed)
    ds = geomola.open_dataset(data)
    samples = evaluation_samples(pol, ds, episodes)
    report = evaluate_offline(pol, samples, batch_size=batch_size, show_progress=console.is_terminal)
    folder = out or policy / "eval"
    json_path = report.save_json(folder / "evaluation.json")
    png = plot_trajectories(report, folder / "trajectories.png")
    steps = report.steps if report.steps is not None else pol.model.config.diffusion_steps
    print_report(report, f"{policy} on {data} ({episodes} episodes, {report.sampler} {steps} steps)")
    print_keypose_table(report)
    console.print(f"wrote {json_path} and {png}")


def register(app: typer.Typer) -> None:
    """Attach `geomola evaluate` to the app."""
    app.command("evaluate")(evaluate)
