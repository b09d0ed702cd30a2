"""Offline action metrics of a policy on keypose samples, per task, per keypose index and overall.

For every sample and arm, the predicted pose at the last horizon step (the next keypose) is
compared with the true one: position error (cm), geodesic rotation error (degrees), gripper
accuracy (probability > 0.5 against target > 0.5), and whether the keypose is within 1 cm and
5 degrees. In trajectory mode the mean position error over the whole horizon is reported too.
Per keypose index (the target's place in its episode's keypose list) the same metrics show which
step of a task the policy misses, e.g. the pose above the cube.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from torch.utils.data import Dataset as TorchDataset

from geomola.data.dataset import Dataset
from geomola.data.keypose_samples import KeyposeSampleDataset
from geomola.eval.inspect_codes import select_episodes
from geomola.eval.policy_api import Policy
from geomola.geometry import geodesic_angle_torch, quat_xyzw_to_matrix_torch
from geomola.runs.progress import Progress
from geomola.runs.samples import WithLatentCodes, latent_codes, sample_dataset

WITHIN_CM, WITHIN_DEG = 1.0, 5.0


@dataclass
class Metrics:
    """Summary of a set of keyposes (one per sample and arm)."""

    n: int
    position_error_cm: float
    position_error_cm_median: float
    rotation_error_deg: float
    gripper_accuracy: float
    within_1cm_5deg: float
    trajectory_position_error_cm: float
    position_error_cm_p90: float


@dataclass
class OfflineReport:
    """Metrics overall, per task and per keypose index, the settings that produced them, and the rows."""

    overall: Metrics
    per_task: dict[str, Metrics]
    sampler: str
    steps: int | None
    episodes: list[int]
    rows: list[dict[str, Any]] = field(default_factory=list)
    per_keypose: dict[int, Metrics] = field(default_factory=dict)

    def to_dict(self, with_rows: bool = False) -> dict[str, Any]:
        """JSON-ready dict (per-sample rows only when asked: they hold full trajectories)."""
        out = {
            "overall": asdict(self.overall),
            "per_task": {k: asdict(v) for k, v in self.per_task.items()},
            "per_keypose": {str(k): asdict(v) for k, v in self.per_keypose.items()},
            "sampler": self.sampler,
            "steps": self.steps,
            "episodes": self.episodes,
        }
        if with_rows:
            out["rows"] = self.rows
        return out

    def save_json(self, path: str | Path) -> Path:
        """Write the report (with per-sample errors, without trajectories) atomically."""
        path = Path(path)
        data = self.to_dict()
        data["samples"] = [{k: v for k, v in r.items() if not k.startswith(("pred_", "true_"))} for r in self.rows]
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(data, indent=2))
        tmp.replace(path)
        return path


def pose_errors(pred: dict[str, torch.Tensor], batch: dict[str, Any]) -> dict[str, torch.Tensor]:
    """Per (sample, arm) errors at the last horizon step, and the mean position error over the horizon."""
    tp = batch["target_position"].to(pred["position"])
    pos_err = (pred["position"] - tp).norm(dim=-1) * 100.0  # (B, h, A) cm
    r_pred = quat_xyzw_to_matrix_torch(pred["rotation"][:, -1])
    r_true = quat_xyzw_to_matrix_torch(batch["target_rotation"][:, -1].to(pred["rotation"]))
    rot_err = torch.rad2deg(geodesic_angle_torch(r_pred, r_true))  # (B, A)
    grip_ok = (pred["gripper"][:, -1] > 0.5) == (batch["target_gripper"][:, -1].to(pred["gripper"]) > 0.5)
    return {
        "position_cm": pos_err[:, -1],
        "rotation_deg": rot_err,
        "gripper_ok": grip_ok,
        "trajectory_cm": pos_err.mean(dim=1),
    }


def summarize(rows: Sequence[dict[str, Any]]) -> Metrics:
    """Metrics of per-(sample, arm) rows holding position_cm, rotation_deg, gripper_ok, trajectory_cm."""
    if not rows:
        nan = float("nan")
        return Metrics(0, nan, nan, nan, nan, nan, nan, nan)
    p = np.array([r["position_cm"] for r in rows])
    r = np.array([r_["rotation_deg"] for r_ in rows])
    g = np.array([r_["gripper_ok"] for r_ in rows], dtype=float)
    t = np.array([r_["trajectory_cm"] for r_ in rows])
    within = (p <= WITHIN_CM) & (r <= WITHIN_DEG)
    return Metrics(
        len(rows),
        float(p.mean()),
        float(np.median(p)),
        float(r.mean()),
        float(g.mean()),
        float(within.mean()),
        float(t.mean()),
        float(np.percentile(p, 90)),
    )


def evaluation_samples(
    policy: Policy, ds: Dataset, which: str = "val", show_progress: bool = True
) -> KeyposeSampleDataset | WithLatentCodes:
    """Keypose samples (no augmentation) of the run's train/val split or all episodes, with codes if needed."""
    cfg = policy.cfg
    episodes = select_episodes(len(ds), which, cfg.data.val_episodes, cfg.data.val_seed)
    samples = sample_dataset(cfg, ds, episodes, augment=False, keyframes_only=True)
    if policy.latent_run is None:
        return samples
    return WithLatentCodes(samples, latent_codes(policy.latent_run, ds, episodes, show_progress))


def evaluate_offline(
    policy: Policy, dataset: TorchDataset, batch_size: int = 16, show_progress: bool = True
) -> OfflineReport:
    """Run `policy.predict` over a keypose-sample dataset (with latent codes when the policy needs them)."""
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    rows: list[dict[str, Any]] = []
    with Progress(len(dataset), "evaluating", enabled=show_progress) as bar:
        for batch in loader:
            pred = policy.predict(batch)
            err = {k: v.cpu().numpy() for k, v in pose_errors(pred, batch).items()}
            for i in range(len(batch["task"])):
                for arm in range(err["position_cm"].shape[1]):
                    rows.append(
                        {
                            "task": batch["task"][i],
                            "episode": int(batch["episode"][i]),
                            "frame": int(batch["frame"][i]),
                            "target_frame": int(batch["target_frame"][i]),
                            "arm": arm,
                            "keypose_index": int(batch["keypose_index"][i]) if "keypose_index" in batch else -1,
                            "position_cm": float(err["position_cm"][i, arm]),
                            "rotation_deg": float(err["rotation_deg"][i, arm]),
                            "gripper_ok": bool(err["gripper_ok"][i, arm]),
                            "trajectory_cm": float(err["trajectory_cm"][i, arm]),
                            "pred_position": pred["position"][i, :, arm].cpu().tolist(),
                            "true_position": batch["target_position"][i, :, arm].tolist(),
                        }
                    )
            bar.advance(len(batch["task"]))
    by_task: dict[str, list[dict[str, Any]]] = defaultdict(list)
    by_index: dict[int, list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        by_task[row["task"]].append(row)
        by_index[row["keypose_index"]].append(row)
    episodes = sorted({r["episode"] for r in rows})
    return OfflineReport(
        summarize(rows),
        {k: summarize(v) for k, v in sorted(by_task.items())},
        getattr(policy, "sampler", "?"),
        getattr(policy, "steps", None),
        episodes,
        rows,
        {k: summarize(v) for k, v in sorted(by_index.items())},
    )


def plot_trajectories(report: OfflineReport, path: str | Path, max_episodes: int = 3) -> Path:
    """PNG of predicted against true end-effector positions (x-y and x-z) for a few episodes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    episodes = report.episodes[:max_episodes]
    fig = Figure(figsize=(8.0, 3.2 * max(1, len(episodes))), layout="constrained")
    axes = fig.subplots(max(1, len(episodes)), 2, squeeze=False)
    for row_axes, ep in zip(axes, episodes):
        rows = sorted((r for r in report.rows if r["episode"] == ep and r["arm"] == 0), key=lambda r: r["frame"])
        true = np.array([p for r in rows for p in r["true_position"]])
        pred = np.array([p for r in rows for p in r["pred_position"]])
        for ax, (a, b, name) in zip(row_axes, [(0, 1, "x-y"), (0, 2, "x-z")]):
            ax.plot(true[:, a], true[:, b], "o-", color="tab:blue", label="true", markersize=4)
            ax.plot(pred[:, a], pred[:, b], "x--", color="tab:red", label="predicted", markersize=5)
            ax.set_title(f"episode {ep} ({rows[0]['task']}): {name}", fontsize=9)
            ax.set_xlabel(f"{'xyz'[a]} (m)")
            ax.set_ylabel(f"{'xyz'[b]} (m)")
            ax.set_aspect("equal", adjustable="datalim")
        row_axes[0].legend(fontsize=8)
    fig.suptitle(
        f"next-keypose targets, {report.sampler} {report.steps or ''} steps: "
        f"mean error {report.overall.position_error_cm:.2f} cm",
        fontsize=10,
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=100, format="png")
    tmp.replace(path)
    return path
