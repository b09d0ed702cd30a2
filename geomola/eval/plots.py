"""PNG figures of the codebook report (matplotlib, Agg canvas; no pyplot global state).

Every figure has a title and labelled axes. Figures are written to a temporary name and renamed
into place, so a crash never leaves a half-written PNG.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from geomola.data.preview import height_image, save_figure
from geomola.eval.code_motion import LabelingMotion
from geomola.eval.codebook_stats import CodebookStats


def _save(fig: Figure, path: str | Path) -> Path:
    """Render a figure to PNG atomically (at 110 dpi)."""
    return save_figure(fig, path, dpi=110)


def plot_usage(stats: CodebookStats, path: str | Path) -> Path:
    """Bar chart of frames per code for each position, with perplexity and dead codes in the panel titles."""
    n_s = len(stats.positions)
    fig = Figure(figsize=(max(6.0, 0.12 * stats.num_codes + 2), 2.2 * n_s + 0.6), layout="constrained")
    axes = fig.subplots(n_s, 1, squeeze=False)[:, 0]
    for ax, pos in zip(axes, stats.positions):
        ax.bar(np.arange(stats.num_codes), pos.counts, color="tab:blue", width=0.85)
        ax.set_title(
            f"position {pos.position}: perplexity {pos.perplexity:.1f} of {stats.num_codes}, "
            f"{len(pos.dead_codes)} dead",
            fontsize=9,
        )
        ax.set_ylabel("frames")
        ax.set_xlim(-0.6, stats.num_codes - 0.4)
    axes[-1].set_xlabel("code index")
    fig.suptitle(f"Code usage per position ({stats.num_frames} frames, {stats.distinct_tuples} distinct tuples)")
    return _save(fig, path)


def plot_task_heatmap(stats: CodebookStats, path: str | Path) -> Path:
    """Task-by-code heatmap per position: the fraction of each task's frames that chose each code."""
    n_s = len(stats.positions)
    tasks = stats.tasks
    nmi = {t.labeling: t for t in stats.task_information}
    fig = Figure(
        figsize=(max(6.0, 0.12 * stats.num_codes + 3), (0.25 * len(tasks) + 1.0) * n_s + 0.6), layout="constrained"
    )
    axes = fig.subplots(n_s, 1, squeeze=False)[:, 0]
    image = None
    for j, ax in enumerate(axes):
        table = np.array([stats.task_counts[t][j] for t in tasks], np.float64)
        table = table / np.maximum(table.sum(1, keepdims=True), 1)
        image = ax.imshow(table, aspect="auto", cmap="viridis", vmin=0, vmax=1, interpolation="nearest")
        ax.set_yticks(range(len(tasks)), tasks, fontsize=7)
        info = nmi.get(f"position {j}")
        extra = f": NMI {info.nmi:.2f} (chance {info.nmi_chance:.2f})" if info and info.nmi == info.nmi else ""
        ax.set_title(f"position {j}{extra}", fontsize=9)
        ax.set_ylabel("task")
    axes[-1].set_xlabel("code index")
    if image is not None:
        fig.colorbar(image, ax=list(axes), label="fraction of the task's frames")
    fig.suptitle("Codes per task")
    return _save(fig, path)


def plot_code_motion(labelings: Sequence[LabelingMotion], path: str | Path, min_count: int = 1, arm: int = 0) -> Path:
    """Mean end-effector translation of each code as arrows from the origin: top view (x, y) and side view (x, z)."""
    fig = Figure(figsize=(9.0, 3.6 * len(labelings) + 0.6), layout="constrained")
    axes = fig.subplots(len(labelings), 2, squeeze=False)
    for row, lab in zip(axes, labelings):
        codes = [c for c in lab.codes if c.count >= min_count]
        vecs = np.array([c.translation_mean[arm] for c in codes]).reshape(-1, 3) * 100.0  # cm
        cons = np.array([np.nan if c.consistency is None else c.consistency for c in codes], np.float64)
        colours = np.nan_to_num(cons, nan=0.0)
        span = max(float(np.abs(vecs).max()) if len(vecs) else 0.0, 0.5) * 1.15
        for ax, (i, k) in zip(row, ((0, 1), (0, 2))):
            if len(vecs):
                q = ax.quiver(
                    np.zeros(len(vecs)),
                    np.zeros(len(vecs)),
                    vecs[:, i],
                    vecs[:, k],
                    colours,
                    angles="xy",
                    scale_units="xy",
                    scale=1,
                    cmap="coolwarm",
                    clim=(-1, 1),
                    width=0.006,
                )
                for c, v in zip(codes, vecs):
                    label = "[" + ",".join(map(str, c.codes)) + "]" if len(c.codes) > 1 else str(c.codes[0])
                    ax.annotate(label, (v[i], v[k]), fontsize=6, xytext=(2, 2), textcoords="offset points")
            ax.set_xlim(-span, span)
            ax.set_ylim(-span, span)
            ax.set_aspect("equal")
            ax.axhline(0, color="0.8", lw=0.5)
            ax.axvline(0, color="0.8", lw=0.5)
            ax.set_xlabel(f"{'xyz'[i]} (cm)")
            ax.set_ylabel(f"{'xyz'[k]} (cm)")
            view = "top view" if k == 1 else "side view (+z up)"
            score = "n/a" if lab.consistency is None or lab.consistency != lab.consistency else f"{lab.consistency:.2f}"
            rand = (
                "n/a"
                if lab.consistency_random is None or lab.consistency_random != lab.consistency_random
                else f"{lab.consistency_random:.2f}"
            )
            ax.set_title(f"{lab.labeling}, {view}: consistency {score} (random {rand})", fontsize=8)
        if len(vecs):
            fig.colorbar(q, ax=list(row), label="consistency")
    fig.suptitle("Mean end-effector translation over the horizon, per code")
    return _save(fig, path)


def plot_transfer_grid(
    rows: Sequence[dict], codes: Sequence[int], path: str | Path, z_range: tuple[float, float]
) -> Path:
    """Grid of scenes (rows) x panels (columns): current and predicted RGB, current and predicted pointmap height.

    Each row dict has "title" and any of "rgb", "rgb_pred" ((H, W, 3) in [0, 1]) and
    "pointmap", "pointmap_pred" ((H, W, 3) metres, NaN invalid); missing panels are left blank.
    """
    columns = [
        ("rgb", "current RGB"),
        ("rgb_pred", "predicted RGB"),
        ("pointmap", "current pointmap (height)"),
        ("pointmap_pred", "predicted pointmap (height)"),
    ]
    columns = [c for c in columns if any(c[0] in r for r in rows)]
    fig = Figure(figsize=(2.4 * len(columns), 2.4 * len(rows) + 0.8), layout="constrained")
    axes = fig.subplots(len(rows), len(columns), squeeze=False)
    for r, (row, ax_row) in enumerate(zip(rows, axes)):
        for (key, title), ax in zip(columns, ax_row):
            if key in row:
                img = row[key] if key.startswith("rgb") else height_image(row[key], *z_range)
                ax.imshow(np.clip(img, 0, 1))
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(title, fontsize=8)
            if key == columns[0][0]:
                ax.set_ylabel(row.get("title", f"scene {r}"), fontsize=7)
    fig.suptitle(
        f"Code tuple [{', '.join(map(str, codes))}] applied to {len(rows)} scenes "
        f"(height {z_range[0]:.3f}..{z_range[1]:.3f} m)"
    )
    return _save(fig, path)
