"""`geomola inspect-codes`: encode a dataset's frames with a run's frozen encoder + codebook, then report.

Assignments (the hard code tuple of every frame) come from `geomola.runs.codes`, cached in the
run folder; every frame is encoded with its episode's first instruction paraphrase.
Code to motion uses the end-effector motion from t to the last frame of the run's future window
(t + w * stride, or the next keypose with `options.future=keypose`), counting only frames whose
window ends on a real frame of the episode. The probe (`code_probe`) asks how well the codes at t
alone predict the next keypose, beside the raw observation and chance.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from geomola.data.dataset import Dataset, open_dataset
from geomola.data.sampling import split_episodes
from geomola.data.windows import window_frames
from geomola.errors import ConfigError
from geomola.eval import code_motion as cm
from geomola.eval import code_probe as cp
from geomola.eval import codebook_stats as cs
from geomola.eval import plots as pl
from geomola.eval import probe_samples as ps
from geomola.eval.transfer import transfer_tuple
from geomola.runs.codes import CACHE_DIR, assignments, manifest_sha256
from geomola.runs.latent_run import LoadedRun, load_run
from geomola.schemas.inspect_report import InspectReport

EpisodeSet = Literal["all", "train", "val"]
CONSISTENCY_DEFINITION = (
    "mean cosine similarity over all distinct pairs of unit end-effector translation "
    "directions within a code, frames moving less than min_distance_m left out; "
    "random: the same after a seeded permutation of the codes over frames"
)


def select_episodes(n_episodes: int, which: EpisodeSet, val: float, seed: int) -> list[int]:
    """Episode indices of `which`: all, or the pretraining's own seeded train/val split."""
    if which == "all":
        return list(range(n_episodes))
    if which not in ("train", "val"):
        raise ConfigError(f"--episodes must be all, train or val, got {which!r}")
    train, held = split_episodes(n_episodes, val, seed)
    chosen = train if which == "train" else held
    if not chosen:
        raise ConfigError(f"the run's split (val={val}, seed={seed}) of {n_episodes} episodes has no {which} episodes")
    return chosen


def future_ends(
    length: int, keyposes: Sequence[int], window: int, stride: int, future: str
) -> tuple[np.ndarray, np.ndarray]:
    """Last future frame of every frame's window (`window_frames`) in one episode, and whether it is a real frame."""
    last = [window_frames(t, length, window, stride, future, keyposes) for t in range(length)]
    return np.array([f[1][-1] for f in last], np.int64), np.array([f[3][-1] for f in last], bool)


def frame_motions(
    ds: Dataset, episodes: Sequence[int], window: int, stride: int = 1, future: str = "stride"
) -> tuple[cm.FrameMotion, int]:
    """End-effector motion of every frame of `episodes` to the end of its future window, concatenated in
    episode order, and the horizon: w * stride, or the mean frames to the end (rounded) with keypose futures."""
    parts, spans = [], []
    for e in episodes:
        ep, rec = ds.episode(e), ds.episodes[e]
        ends, real = future_ends(rec.length, rec.keyposes, window, stride, future)
        parts.append(cm.motion_to(ep["ee_pose"], ep["gripper"], ends, real))
        spans.append((ends - np.arange(rec.length))[real])
    span = np.concatenate(spans)
    horizon = window * stride
    if future == "keypose":
        horizon = max(1, round(float(span.mean()))) if span.size else 1
    return cm.FrameMotion.concatenate(parts), horizon


def _nan_to_none(value: Any) -> Any:
    """JSON-safe copy of nested dicts/lists: NaN and inf floats become None."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_nan_to_none(v) for v in value]
    return value


@dataclass
class Inspection:
    """Everything computed for one inspect-codes call (the report plus the in-memory tables)."""

    report: InspectReport
    stats: cs.CodebookStats
    motion_positions: list[cm.LabelingMotion]
    motion_tuples: cm.LabelingMotion
    codes: np.ndarray  # (N, n_s) of the inspected frames, episode order
    encoded_now: int
    encode_seconds: float
    plots: list[Path] = field(default_factory=list)


def analyse(
    codes: np.ndarray,
    tasks: Sequence[str],
    motion: cm.FrameMotion,
    num_codes: int,
    top_k: int = 10,
    permutations: int = 5,
    seed: int = 0,
    min_distance: float = cm.MIN_DISTANCE,
) -> tuple[cs.CodebookStats, list[cm.LabelingMotion], cm.LabelingMotion]:
    """Codebook statistics and code-to-motion tables of assignments (no model involved).

    Usage and task statistics count every frame; the motion tables only frames whose horizon
    ends inside the episode (all frames if none does), since the model's loss masks the
    edge-repeated future frames of the others.
    """
    stats = cs.codebook_stats(codes, tasks, num_codes, top_k, permutations, seed)
    keep = motion.complete if motion.complete.any() else np.ones(len(codes), bool)
    uniq, labels, _ = cs.tuple_labels(codes)
    codes, labels, motion = codes[keep], labels[keep], motion.select(keep)
    positions = []
    for j in range(codes.shape[1]):
        used = {int(c): [int(c)] for c in np.unique(codes[:, j])}
        positions.append(
            cm.labeling_motion(motion, codes[:, j], used, f"position {j}", 1, permutations, seed, min_distance)
        )
    top = {i: [int(x) for x in uniq[i]] for i in range(min(top_k, len(uniq)))}
    tuples = cm.labeling_motion(motion, labels, top, "top tuples", 1, permutations, seed, min_distance)
    return stats, positions, tuples


def _labeling_dict(lab: cm.LabelingMotion) -> dict:
    """LabelingMotion as the report's dict."""
    return {
        "labeling": lab.labeling,
        "consistency": lab.consistency,
        "consistency_random": lab.consistency_random,
        "codes": [asdict(c) for c in lab.codes],
    }


def build_report(
    ds: Dataset,
    run: LoadedRun,
    which: EpisodeSet,
    episodes: Sequence[int],
    cache: Path,
    stats: cs.CodebookStats,
    positions: list[cm.LabelingMotion],
    tuples: cm.LabelingMotion,
    horizon: int,
    permutations: int,
    min_distance: float,
    transfer: dict | None = None,
    plots: Sequence[Path] = (),
    probe: dict | None = None,
) -> InspectReport:
    """The validated `InspectReport` of one inspection."""
    frames = {t: int(np.asarray(h)[0].sum()) for t, h in stats.task_counts.items()}
    data = {
        "dataset": {
            "path": str(Path(ds.path).resolve()),
            "manifest_sha256": manifest_sha256(ds),
            "source": ds.manifest.source,
            "num_episodes": len(ds),
        },
        "run": {
            "path": str(run.path.resolve()),
            "checkpoint_step": run.step,
            "num_codes": run.num_codes,
            "positions": run.positions,
            "window": run.window,
            "assignments": str(cache),
        },
        "episodes": which,
        "episode_indices": [int(e) for e in episodes],
        "codebook": {
            "num_frames": stats.num_frames,
            "positions": [asdict(p) for p in stats.positions],
            "distinct_tuples": stats.distinct_tuples,
            "top_tuples": [asdict(t) for t in stats.top_tuples],
        },
        "tasks": {
            "names": stats.tasks,
            "frames": frames,
            "histograms": stats.task_counts,
            "information": [asdict(t) for t in stats.task_information],
        },
        "motion": {
            "horizon": horizon,
            "future": run.future,
            "frames": sum(c.count for c in positions[0].codes),
            "min_distance_m": min_distance,
            "consistency_definition": CONSISTENCY_DEFINITION,
            "permutations": permutations,
            "positions": [_labeling_dict(p) for p in positions],
            "tuples": _labeling_dict(tuples),
        },
        "transfer": transfer,
        "probe": probe,
        "plots": [str(p) for p in plots],
    }
    return InspectReport.model_validate(_nan_to_none(data))


def probe_section(
    ds: Dataset,
    episodes: Sequence[int],
    codes: dict[int, np.ndarray],
    num_codes: int,
    dense_stride: int = 1,
    seed: int = 0,
) -> dict:
    """The report's probe section: codes, raw observation, both, and chance predicting the next keypose
    ("skipped" with the reason when fewer than two episodes hold keypose samples)."""
    samples = ps.probe_samples(ds, episodes, codes, dense_stride)
    n_eps = 0 if samples is None else len(np.unique(samples.episodes))
    section: dict[str, Any] = {
        "status": "skipped",
        "samples": 0 if samples is None else len(samples.episodes),
        "episodes": n_eps,
        "folds": 0,
        "arms": 0 if samples is None else samples.gripper.shape[1],
        "dense_stride": dense_stride,
        "observation_definition": ps.OBSERVATION_DEFINITION,
    }
    if n_eps < 2:
        section["message"] = (
            "the probe needs keypose samples in at least 2 episodes to split train and test by episode; "
            f"episodes with samples: {n_eps} of {len(episodes)} inspected"
        )
        return section
    onehot = ps.code_features(samples.codes, num_codes)
    inputs = {
        "codes": onehot,
        "observation": samples.observation,
        "codes+observation": np.concatenate([onehot, samples.observation], axis=1),
    }
    scores, folds = cp.probe(inputs, samples.displacement, samples.gripper, samples.episodes, seed)
    counts = np.bincount(samples.gripper.ravel(), minlength=len(cp.GRIPPER_CLASSES))
    section.update(
        status="ok",
        folds=folds,
        gripper_classes={c: int(n) for c, n in zip(cp.GRIPPER_CLASSES, counts)},
        inputs=[asdict(s) for s in scores],
    )
    return section


def parse_tuple(text: str, positions: int, num_codes: int) -> list[int]:
    """'1,1,5,7' or '[1, 1, 5, 7]' -> [1, 1, 5, 7], checked against n_s and the codebook size."""
    parts = [p for p in text.strip().strip("[]()").replace(" ", ",").split(",") if p]
    try:
        codes = [int(p) for p in parts]
    except ValueError:
        raise ConfigError(
            f"--transfer {text!r}: expected {positions} comma-separated code indices, e.g. 1,1,5,7"
        ) from None
    if len(codes) != positions or any(not 0 <= c < num_codes for c in codes):
        raise ConfigError(f"--transfer {text!r}: expected {positions} codes each in 0..{num_codes - 1}")
    return codes


def inspect_codes(
    data: str | Path,
    latents: str | Path | LoadedRun,
    which: EpisodeSet = "all",
    json_path: str | Path | None = None,
    plots_dir: str | Path | None = None,
    transfer: str | Sequence[int] | None = None,
    scenes: int = 4,
    batch_size: int = 32,
    num_workers: int = 0,
    top_k: int = 10,
    permutations: int = 5,
    seed: int = 0,
    min_distance: float = cm.MIN_DISTANCE,
    transfer_steps: int | None = None,
    show_progress: bool = True,
    probe: bool = True,
    probe_stride: int = 1,
) -> Inspection:
    """Encode (or read back) the codes of the chosen episodes and compute the whole report
    (`probe`: also the next-keypose probe over keypose samples every `probe_stride` frames)."""
    ds = open_dataset(data)
    run = latents if isinstance(latents, LoadedRun) else load_run(latents)
    episodes = select_episodes(len(ds), which, run.val_episodes, run.val_seed)
    t0 = time.perf_counter()
    per_ep, cache, encoded = assignments(run, ds, episodes, batch_size, num_workers, show_progress)
    seconds = time.perf_counter() - t0
    codes = np.concatenate([per_ep[e] for e in episodes])
    tasks = np.concatenate([[ds.episodes[e].task] * ds.episodes[e].length for e in episodes])
    motion, horizon = frame_motions(ds, episodes, run.window, run.stride, run.future)
    stats, positions, tuples = analyse(codes, tasks, motion, run.num_codes, top_k, permutations, seed, min_distance)

    transfer_dict = None
    plots: list[Path] = []
    if transfer is not None:
        text = transfer if isinstance(transfer, str) else ",".join(str(int(c)) for c in transfer)
        tup = parse_tuple(text, run.positions, run.num_codes)
        out_dir = Path(plots_dir) if plots_dir is not None else run.path / CACHE_DIR
        png = out_dir / f"transfer-{'-'.join(map(str, tup))}.png"
        res = transfer_tuple(run, ds, episodes, tup, scenes, png, steps=transfer_steps, seed=seed)
        transfer_dict = res.as_dict()
        plots.append(png)
    if plots_dir is not None:
        pdir = Path(plots_dir)
        plots += [
            pl.plot_usage(stats, pdir / "code_usage.png"),
            pl.plot_task_heatmap(stats, pdir / "task_codes.png"),
            pl.plot_code_motion(positions + [tuples], pdir / "code_motion.png"),
        ]
    probe_dict = probe_section(ds, episodes, per_ep, run.num_codes, probe_stride, seed) if probe else None
    report = build_report(
        ds,
        run,
        which,
        episodes,
        cache,
        stats,
        positions,
        tuples,
        horizon,
        permutations,
        min_distance,
        transfer_dict,
        plots,
        probe_dict,
    )
    if json_path is not None:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(report.model_dump_json(indent=2))
        tmp.replace(path)
    return Inspection(report, stats, positions, tuples, codes, encoded, seconds, plots)
