"""The pure part of benchmarks/ablation.py: per-seed results pooled into one cell per (demos, variant),
the paper's ordering check with the full - no-latents difference and its interval, the printed table,
the JSON figures and the bar chart. No training or simulation here, so it is unit-tested on its own."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geomola.sim.stages import wilson_interval

# the paper's ablation, strongest first: full >= w/o RGB >= w/o pointmap >= no latents
VARIANTS = ("full", "no-rgb", "no-pointmap", "no-latents")
# the full model pretrained otherwise, outside the ordering: on other frame windows (issue 15, item 2),
# past and future at stride 1 (the paper's w consecutive frames) or the future spread up to the next
# keypose; and with the past hidden from the future predictor on half or all of the training samples
OTHER_VARIANTS = ("full-stride1", "full-keypose", "full-pastdrop", "full-nopast", "full-hidecur")
ALL_VARIANTS = VARIANTS + OTHER_VARIANTS
LABELS = {
    "full": "full latents",
    "no-rgb": "w/o RGB",
    "no-pointmap": "w/o pointmap",
    "no-latents": "no latents",
    "full-stride1": "full, stride 1",
    "full-keypose": "full, keypose future",
    "full-pastdrop": "full, past dropout 0.5",
    "full-nopast": "full, past dropout 1",
    "full-hidecur": "full, current frame hidden",
}
GOAL_POINTS = 0.10  # full - no latents at 10 demos (issue 15)
RIGHT_ARM = 1  # ALOHA's arms: 0 left, 1 right (the one that goes above the cube at keypose index 1)
ABOVE_CUBE = 1  # keypose index of the pose above the cube


def newcombe_interval(k1: int, n1: int, k2: int, n2: int, z: float = 1.96) -> tuple[float, float]:
    """Newcombe's hybrid score interval (his method 10) of the difference p1 - p2 of two proportions,
    built from each one's Wilson interval; like those it stays sensible at 0 and n successes."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z)
    l2, u2 = wilson_interval(k2, n2, z)
    d = p1 - p2
    return d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)


def _quantiles(values: Sequence[float]) -> tuple[float | None, float | None]:
    """(median, p90) of the values, None for none (numpy's linear percentile, as `geomola evaluate`)."""
    if not len(values):
        return None, None
    a = np.asarray(values, dtype=float)
    return float(np.median(a)), float(np.percentile(a, 90))


def heldout_summary(errors: Sequence[Sequence[float]]) -> dict[str, Any]:
    """Next-keypose position error (cm) pooled over seeds: rows (keypose index, arm, error cm), one per
    held-out sample and arm. Overall, at the pose above the cube (both arms) and there for the right arm."""
    rows = [(int(i), int(a), float(e)) for i, a, e in errors]
    median, p90 = _quantiles([e for _, _, e in rows])
    idx1_median, idx1_p90 = _quantiles([e for i, _, e in rows if i == ABOVE_CUBE])
    right_median, right_p90 = _quantiles([e for i, a, e in rows if i == ABOVE_CUBE and a == RIGHT_ARM])
    return {
        "samples": len(rows),
        "median_cm": median,
        "p90_cm": p90,
        "idx1_median_cm": idx1_median,
        "idx1_p90_cm": idx1_p90,
        "idx1_right_median_cm": right_median,
        "idx1_right_p90_cm": right_p90,
    }


def aggregate_cell(demos: int, variant: str, runs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One (demos, variant) cell from its per-seed runs.

    A run: seed, successes, episodes, train_seconds, steps and heldout_errors (rows of
    `heldout_summary`). The success mean is over seeds; the 95 % Wilson interval is of the pooled
    count (all seeds' episodes together), so it holds the rollout noise, not the seed-to-seed spread,
    which the per-seed counts show.
    """
    runs = sorted(runs, key=lambda r: r["seed"])
    k = sum(int(r["successes"]) for r in runs)
    n = sum(int(r["episodes"]) for r in runs)
    rates = [r["successes"] / r["episodes"] for r in runs if r["episodes"]]
    seconds = [float(r["train_seconds"]) for r in runs if r.get("train_seconds") is not None]
    return {
        "demos": demos,
        "variant": variant,
        "seeds": [int(r["seed"]) for r in runs],
        "successes": [int(r["successes"]) for r in runs],
        "episodes": [int(r["episodes"]) for r in runs],
        "success_mean": float(np.mean(rates)) if rates else None,
        "pooled_successes": k,
        "pooled_episodes": n,
        "success_wilson_95": list(wilson_interval(k, n)) if n else None,
        "heldout": heldout_summary([row for r in runs for row in r.get("heldout_errors", [])]),
        "steps": [r.get("steps") for r in runs],
        "train_seconds": seconds,
        "train_seconds_mean": float(np.mean(seconds)) if seconds else None,
    }


def ordering(cells: Sequence[Mapping[str, Any]], demos: int) -> dict[str, Any]:
    """Whether full >= w/o RGB >= w/o pointmap >= no latents holds (mean success over seeds; ties hold)
    among the variants present at `demos`, and full - no latents (pooled rates, the same as the means
    when every seed has as many episodes) with Newcombe's 95 % interval of the pooled counts."""
    at = {c["variant"]: c for c in cells if c["demos"] == demos and c["success_mean"] is not None}
    present = [v for v in VARIANTS if v in at]
    violations = [f"{a} < {b}" for a, b in zip(present, present[1:]) if at[a]["success_mean"] < at[b]["success_mean"]]
    out: dict[str, Any] = {
        "demos": demos,
        "variants": present,
        "success_mean": {v: at[v]["success_mean"] for v in present},
        "holds": len(present) >= 2 and not violations,
        "violations": violations,
        "full_minus_no_latents": None,
    }
    if "full" in at and "no-latents" in at:
        f, b = at["full"], at["no-latents"]
        lo, hi = newcombe_interval(
            f["pooled_successes"], f["pooled_episodes"], b["pooled_successes"], b["pooled_episodes"]
        )
        d = f["pooled_successes"] / f["pooled_episodes"] - b["pooled_successes"] / b["pooled_episodes"]
        out["full_minus_no_latents"] = {
            "difference": d,
            "newcombe_95": [lo, hi],
            "goal_points": GOAL_POINTS,
            "goal_met": d >= GOAL_POINTS - 1e-12,
            "interval_above_zero": lo > 0,
        }
    return out


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def _cm(a: float | None, b: float | None) -> str:
    return "-" if a is None or b is None else f"{a:.2f}/{b:.2f}"


def table_lines(cells: Sequence[Mapping[str, Any]]) -> list[str]:
    """The printed table: one row per (demos, variant), fewest demos first, the paper's variant order."""
    head = (
        f"{'demos':>5s} {'variant':13s} {'seeds':>5s} {'success':>7s} {'95% Wilson':>10s}  {'per seed':18s} "
        f"{'held-out cm':>11s} {'idx1 cm':>11s} {'idx1 R cm':>11s} {'train s':>7s}"
    )
    lines = [head]
    order = {v: i for i, v in enumerate(ALL_VARIANTS)}
    for c in sorted(cells, key=lambda c: (c["demos"], order.get(c["variant"], len(order)))):
        w = c["success_wilson_95"]
        h = c["heldout"]
        per_seed = " ".join(f"{k}/{n}" for k, n in zip(c["successes"], c["episodes"]))
        secs = c["train_seconds_mean"]
        lines.append(
            f"{c['demos']:5d} {c['variant']:13s} {len(c['seeds']):5d} {_pct(c['success_mean']):>7s} "
            f"{('-' if w is None else f'{100 * w[0]:.0f}-{100 * w[1]:.0f}%'):>10s}  {per_seed:18s} "
            f"{_cm(h['median_cm'], h['p90_cm']):>11s} {_cm(h['idx1_median_cm'], h['idx1_p90_cm']):>11s} "
            f"{_cm(h['idx1_right_median_cm'], h['idx1_right_p90_cm']):>11s} "
            f"{('-' if secs is None else f'{secs:.0f}'):>7s}"
        )
    return lines


def ordering_lines(check: Mapping[str, Any]) -> list[str]:
    """The ordering verdict and the full - no-latents difference at one number of demos."""
    order = " >= ".join(f"{v} {_pct(check['success_mean'][v])}" for v in check["variants"])
    verdict = (
        "holds"
        if check["holds"]
        else "does NOT hold" + (f" ({', '.join(check['violations'])})" if check["violations"] else "")
    )
    lines = [f"{check['demos']} demos: ordering {order}: {verdict}"] if len(check["variants"]) >= 2 else []
    gap = check["full_minus_no_latents"]
    if gap is not None:
        lo, hi = gap["newcombe_95"]
        lines.append(
            f"{check['demos']} demos: full - no latents = {100 * gap['difference']:+.0f} points "
            f"(95% Newcombe {100 * lo:+.0f} to {100 * hi:+.0f}); goal >= {100 * gap['goal_points']:.0f}: "
            f"{'met' if gap['goal_met'] else 'not met'}"
        )
    return lines


def goal_demos(labelled: Sequence[int]) -> int:
    """The number of demos the goal is stated at: 10 when measured, else the fewest measured."""
    return 10 if 10 in labelled else min(labelled)


def plot_bars(cells: Sequence[Mapping[str, Any]], path: Path, title: str) -> Path:
    """Success (%) per variant, grouped by the number of labelled demos, with the pooled Wilson interval."""
    from matplotlib.figure import Figure

    demos = sorted({c["demos"] for c in cells})
    variants = [v for v in ALL_VARIANTS if any(c["variant"] == v for c in cells)]
    at = {(c["demos"], c["variant"]): c for c in cells}
    width = 0.8 / max(1, len(variants))
    fig = Figure(figsize=(5.5, 3.4))
    ax = fig.add_subplot()
    for j, v in enumerate(variants):
        xs, ys, lo, hi = [], [], [], []
        for i, n in enumerate(demos):
            c = at.get((n, v))
            if c is None or c["success_mean"] is None:
                continue
            p, (wl, wh) = c["pooled_successes"] / c["pooled_episodes"], c["success_wilson_95"]
            xs.append(i - 0.4 + width * (j + 0.5))
            ys.append(100 * p)
            lo.append(100 * max(0.0, p - wl))
            hi.append(100 * max(0.0, wh - p))
        ax.bar(xs, ys, width, yerr=[lo, hi], capsize=3, label=LABELS.get(v, v))
    ax.set_xticks(range(len(demos)), [f"{n} demos" for n in demos])
    ax.set_ylabel("success (%), 95 % Wilson")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title, fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path
