"""`geomola inspect-codes`: what the codebook of a pretraining run learned (usage, tasks, motion, transfer, probe)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from geomola.cli.console import console
from geomola.cli.options import Split, Threads, apply_threads


def _fmt(x: float | None, spec: str = ".2f") -> str:
    """A float for a table cell ('-' when undefined)."""
    return "-" if x is None or x != x else format(x, spec)


def _tuple_text(codes: list[int]) -> str:
    """[1, 1, 5, 7] as '1,1,5,7'."""
    return ",".join(map(str, codes))


def print_report(report) -> None:
    """Rich tables of an InspectReport: usage per position, top tuples, task information, code -> motion."""
    cb = report.codebook
    console.print(
        f"[bold]{report.dataset.path}[/] ({report.dataset.source}), {report.episodes} episodes "
        f"({len(report.episode_indices)}), {cb.num_frames} frames; run {report.run.path} "
        f"step {report.run.checkpoint_step}, codebook {report.run.num_codes} x {report.run.positions} positions"
    )
    usage = Table(title="code usage per position")
    for col in ("position", "perplexity", "utilisation", "dead codes", "most used (frames)"):
        usage.add_column(col, justify="left" if col == "most used (frames)" else "right")
    for p in cb.positions:
        top = sorted(range(len(p.counts)), key=lambda k: -p.counts[k])[:3]
        usage.add_row(
            str(p.position),
            f"{p.perplexity:.1f} / {report.run.num_codes}",
            f"{100 * p.utilisation:.0f} %",
            str(len(p.dead_codes)),
            ", ".join(f"{k} ({p.counts[k]})" for k in top if p.counts[k]),
        )
    console.print(usage)

    motion = {tuple(c.codes): c for c in report.motion.tuples.codes}
    tuples = Table(title=f"top code tuples ({cb.distinct_tuples} distinct)")
    for col in (
        "tuple",
        "frames",
        "share",
        "cumulative",
        "consistency",
        "random",
        f"motion to the next keypose (~{report.motion.horizon} frames)"
        if report.motion.future == "keypose"
        else f"motion over next {report.motion.horizon} frames",
    ):
        tuples.add_column(
            col, justify="left" if col in ("tuple",) or col.startswith("motion") else "right", no_wrap=col == "tuple"
        )
    for t in cb.top_tuples:
        m = motion.get(tuple(t.codes))
        tuples.add_row(
            _tuple_text(t.codes),
            str(t.count),
            f"{100 * t.fraction:.1f} %",
            f"{100 * t.cumulative:.1f} %",
            _fmt(m.consistency if m else None),
            _fmt(m.consistency_random if m else None),
            m.description if m else "",
        )
    console.print(tuples)

    info = Table(title="task information (NMI, arithmetic normalisation; chance = permuted tasks)")
    for col in ("codes", "NMI", "chance", "MI (nats)"):
        info.add_column(col, justify="left" if col == "codes" else "right")
    for t in report.tasks.information:
        info.add_row(t.labeling, _fmt(t.nmi, ".3f"), _fmt(t.nmi_chance, ".3f"), _fmt(t.mutual_information, ".3f"))
    console.print(info)

    per_code = Table(title="code -> end-effector motion (per position)")
    for col in ("position", "code", "frames", "consistency", "random", "mean translation (cm)", "motion"):
        per_code.add_column(
            col,
            justify="left" if col in ("motion", "mean translation (cm)") else "right",
            no_wrap=col == "mean translation (cm)",
        )
    for lab in report.motion.positions:
        for c in lab.codes:
            d = c.translation_mean[0]
            per_code.add_row(
                lab.labeling.split()[-1],
                str(c.codes[0]),
                str(c.count),
                _fmt(c.consistency),
                _fmt(c.consistency_random),
                " ".join(f"{100 * v:+.1f}" for v in d),
                c.description,
            )
    console.print(per_code)
    summary = ", ".join(
        f"{lab.labeling} {_fmt(lab.consistency)} (random {_fmt(lab.consistency_random)})"
        for lab in report.motion.positions
    )
    console.print(
        f"consistency: {summary}; top tuples {_fmt(report.motion.tuples.consistency)} "
        f"(random {_fmt(report.motion.tuples.consistency_random)})"
    )
    if report.transfer is not None:
        tr = report.transfer
        moved = (
            "no point moved more than the threshold"
            if tr.mean_displacement is None
            else "(" + ", ".join(f"{100 * v:+.1f}" for v in tr.mean_displacement) + f") cm: {tr.description}"
        )
        console.print(
            f"transfer [{_tuple_text(tr.codes)}] on {len(tr.scenes)} scenes, mean displacement of the points "
            f"moving more than {100 * tr.move_threshold_m:.0f} cm {moved} -> {tr.png}"
        )
        for s in tr.scenes:
            mean = (
                "-" if s.mean_displacement is None else " ".join(f"{100 * v:+.1f}" for v in s.mean_displacement) + " cm"
            )
            console.print(
                f"  ep {s.episode} t={s.frame} ({s.task}), own codes [{_tuple_text(s.encoded_codes)}]: "
                f"moving {_fmt(s.moving_fraction and 100 * s.moving_fraction, '.1f')} %, mean {mean}"
            )
    if report.probe is not None:
        print_probe(report.probe)
    for p in report.plots:
        console.print(f"plot {p}")


def print_probe(probe) -> None:
    """The probe's table: each input's held-out next-keypose scores, or why the probe was skipped."""
    if probe.status == "skipped":
        console.print(f"probe skipped: {probe.message}")
        return
    table = Table(
        title=f"probe: the next-keypose displacement and gripper change from each input ({probe.samples} samples, {probe.episodes} episodes, "
        f"{probe.folds} folds split by episode)"
    )
    for col in ("input", "features", "error median (cm)", "error mean (cm)", "R^2", "gripper acc", "balanced acc"):
        table.add_column(col, justify="left" if col == "input" else "right")
    for row in probe.inputs:
        table.add_row(
            row.input,
            str(row.features),
            _fmt(row.displacement_median_cm),
            _fmt(row.displacement_mean_cm),
            _fmt(row.displacement_r2, ".3f"),
            f"{100 * row.gripper_accuracy:.1f} %",
            f"{100 * row.gripper_balanced_accuracy:.1f} %",
        )
    console.print(table)
    classes = ", ".join(f"{k} {v}" for k, v in probe.gripper_classes.items())
    console.print(f"gripper changes (sample x arm): {classes}; observation: {probe.observation_definition}")


def inspect_codes(
    data: Path = typer.Option(..., "--data", help="a converted dataset folder"),
    latents: Path = typer.Option(..., "--latents", help="a `geomola pretrain` run folder"),
    episodes: Split = typer.Option("all", "--episodes", help="all | train | val (the run's own seeded split)"),
    json_file: Path = typer.Option(None, "--json", help="write the JSON report (schemas/inspect_report.schema.json)"),
    plots: Path = typer.Option(None, "--plots", help="folder for PNG plots"),
    transfer: str = typer.Option(
        None, "--transfer", help="a code tuple, e.g. 1,1,5,7: predict its future on --scenes scenes"
    ),
    scenes: int = typer.Option(4, "--scenes", help="number of scenes for --transfer"),
    batch_size: int = typer.Option(32, "--batch-size", help="frames per encoding batch"),
    workers: int = typer.Option(0, "--workers", help="data-loading worker processes"),
    top: int = typer.Option(10, "--top", help="number of most frequent tuples to report"),
    seed: int = typer.Option(0, "--seed", help="seed of the random baselines, the transfer sampling, the probe folds"),
    probe: bool = typer.Option(
        True, "--probe/--no-probe", help="predict the next keypose from the codes, the raw observation and chance"
    ),
    threads: Threads = None,
) -> None:
    """Codebook usage, per-task codes, code -> motion. Example: geomola inspect-codes --data out/open_drawer --latents runs/pre --plots plots"""
    from geomola.errors import ConfigError
    from geomola.eval.inspect_codes import inspect_codes as run_inspection

    if episodes not in ("all", "train", "val"):
        raise ConfigError(f"--episodes must be all, train or val, got {episodes!r}")
    if scenes < 1:
        raise ConfigError(f"--scenes must be >= 1, got {scenes}")
    apply_threads(threads)
    result = run_inspection(
        data,
        latents,
        episodes,
        json_path=json_file,
        plots_dir=plots,
        transfer=transfer,
        scenes=scenes,
        batch_size=batch_size,
        num_workers=workers,
        top_k=top,
        seed=seed,
        show_progress=True,
        probe=probe,
    )
    origin = (
        f"encoded {result.encoded_now} frames in {result.encode_seconds:.1f} s"
        if result.encoded_now
        else "assignments read back from the run folder"
    )
    console.print(f"{origin}: {result.report.run.assignments}")
    print_report(result.report)
    if json_file is not None:
        console.print(f"report {json_file}")


def register(app: typer.Typer) -> None:
    """Add the `inspect-codes` command to the main app."""
    app.command("inspect-codes")(inspect_codes)
