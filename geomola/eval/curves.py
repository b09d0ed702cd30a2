"""Training curves of a run folder: every `metrics.jsonl` in it drawn as one PNG of panels.

Panels group the Trainer's keys by what they say: losses per branch, learning rate, gradient norm,
codebook perplexity, utilisation, dead codes, future-prediction errors; train and validation
records are drawn as solid and dashed lines. Codebook collapse shows as perplexity and
utilisation falling while dead codes climb.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from geomola.data.preview import save_figure
from geomola.errors import ConfigError, InputError
from geomola.runs.metrics_log import METRICS_NAME, read_metrics_file, record_scalars


@dataclass(frozen=True)
class Panel:
    """A subplot: its title, y label, whether its y axis is logarithmic, and how it picks keys."""

    title: str
    ylabel: str
    log: bool = False

    def takes(self, key: str) -> bool:
        """Whether metric `key` belongs in this panel."""
        return _panel_of(key) == self.title


PANELS = (
    Panel("losses", "loss", log=True),
    Panel("learning rate", "lr", log=True),
    Panel("gradient norm", "norm", log=True),
    Panel("codebook perplexity", "perplexity"),
    Panel("codebook utilisation", "fraction of codes"),
    Panel("dead codes", "codes"),
    Panel("future pointmap error", "mm"),
    Panel("future RGB", "PSNR (dB)"),
    Panel("throughput", "samples / s"),
    Panel("other", "value"),
)


def _panel_of(key: str) -> str:
    """The panel title of a metric key (the Trainer's and the models' naming)."""
    if key.startswith("loss") or key in ("rec", "kl"):  # the VAEs log their terms as rec and kl
        return "losses"
    if key == "lr":
        return "learning rate"
    if key == "grad_norm":
        return "gradient norm"
    if key.endswith("perplexity"):
        return "codebook perplexity"
    if key.endswith("utilisation"):
        return "codebook utilisation"
    if key in ("dead_codes", "replaced_codes"):
        return "dead codes"
    if key.endswith("_mm"):
        return "future pointmap error"
    if key.endswith("psnr"):
        return "future RGB"
    if key == "samples_per_s":
        return "throughput"
    return "other"


def find_metrics(run: str | Path) -> list[Path]:
    """The metrics files of a run: RUN itself (a .jsonl), RUN/metrics.jsonl and RUN/*/metrics.jsonl."""
    run = Path(run)
    if run.is_file():
        return [run]
    if not run.is_dir():
        raise InputError(run, "no such run folder")
    found = [run / METRICS_NAME] if (run / METRICS_NAME).is_file() else []
    found += sorted(p for p in run.glob(f"*/{METRICS_NAME}"))
    if not found:
        raise InputError(run, f"holds no {METRICS_NAME} (nor do its sub-folders): is it a training run folder?")
    return found


def series(records: Sequence[dict[str, Any]]) -> dict[tuple[str, str], tuple[list[int], list[float]]]:
    """Per (split, key): the steps and finite values of every numeric metric, in record order."""
    out: dict[tuple[str, str], tuple[list[int], list[float]]] = {}
    for r in records:
        for split, key, step, value in record_scalars(r):
            xs, ys = out.setdefault((split, key), ([], []))
            xs.append(step)
            ys.append(value)
    return out


def curves_figure(records: Sequence[dict[str, Any]], title: str) -> Figure:
    """A figure with one panel per metric group that has data; train solid, validation dashed."""
    data = series(records)
    used = [p for p in PANELS if any(p.takes(key) for _, key in data)]
    if not used:
        raise ValueError("no numeric metrics with a step to plot")
    cols = min(3, len(used))
    rows = math.ceil(len(used) / cols)
    fig = Figure(figsize=(4.6 * cols, 3.2 * rows + 0.5), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, panel in zip(axes, used):
        keys = sorted({key for _, key in data if panel.takes(key)})
        for (split, key), (xs, ys) in sorted(data.items(), key=lambda item: (item[0][1], item[0][0] != "train")):
            if not panel.takes(key):
                continue
            colour = f"C{keys.index(key) % 10}"  # a key keeps its colour across splits
            ax.plot(
                xs,
                ys,
                color=colour,
                linestyle="-" if split == "train" else "--",
                marker="." if len(xs) < 30 or split != "train" else None,
                label=f"{key} ({split})" if split != "train" else key,
            )
        if panel.log and all(y > 0 for line in ax.get_lines() for y in line.get_ydata()):
            ax.set_yscale("log")
        ax.set_title(panel.title, fontsize=10)
        ax.set_xlabel("step")
        ax.set_ylabel(panel.ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6 if len(keys) > 4 else 7)
    for ax in axes[len(used) :]:
        ax.set_visible(False)
    fig.suptitle(title)
    return fig


def plot_name(run: Path, metrics: Path) -> str:
    """The PNG name of one metrics file: its folder relative to the run ('vae_rgb', 'latents'), or the run's."""
    rel = metrics.parent.relative_to(run) if run.is_dir() and metrics.is_relative_to(run) else Path()
    return "_".join(rel.parts) or (run.name if run.is_dir() else metrics.stem)


def plot_run(run: str | Path, out: str | Path | None = None) -> list[Path]:
    """Draw every metrics.jsonl of a run folder as OUT/NAME.png (default OUT: RUN/plots); returns the PNGs."""
    run = Path(run)
    files = find_metrics(run)
    out = Path(out) if out is not None else (run if run.is_dir() else run.parent) / "plots"
    written = []
    for path in files:
        records = read_metrics_file(path)
        name = plot_name(run, path)
        try:
            fig = curves_figure(records, f"{name}: {path}")
        except ValueError as exc:
            raise InputError(path, str(exc)) from None
        written.append(save_figure(fig, out / f"{name}.png"))
    return written


def write_tensorboard(run: str | Path) -> list[Path]:
    """Mirror every metrics.jsonl of a run into TensorBoard event files in a `tensorboard/` folder beside it.

    Tags are SPLIT/KEY at the record's step; the folder is rewritten whole, so running this again
    after more training gives one copy of every point. Needs the `tensorboard` package.
    """
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        raise ConfigError(
            f"--log tensorboard needs the tensorboard package ({exc}): pip install 'geomola[viz]'"
        ) from None
    import shutil

    folders = []
    for path in find_metrics(run):
        folder = path.parent / "tensorboard"
        tmp = path.parent / ".tensorboard.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        writer = SummaryWriter(log_dir=str(tmp))
        for (split, key), (xs, ys) in series(read_metrics_file(path)).items():
            for x, y in zip(xs, ys):
                writer.add_scalar(f"{split}/{key}", y, global_step=x)
        writer.close()
        shutil.rmtree(folder, ignore_errors=True)
        tmp.replace(folder)
        folders.append(folder)
    return folders
