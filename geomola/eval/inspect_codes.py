"""`geomola inspect-codes`: encode a dataset's frames with a run's frozen encoder + codebook, then report.

Assignments (the hard code tuple of every frame) are cached in the run folder,
`RUN/inspect/codes-<key>.npz`, keyed by the dataset's resolved path, the SHA-256 of its
manifest and the checkpoint step; a re-run on the same data and checkpoint reads them back and
only encodes episodes not yet in the file. Every frame is encoded with the episode's first
instruction paraphrase (so a frame's codes do not depend on which episodes are inspected).
Code to motion uses the end-effector motion over horizon = w * stride frames (the span the
model's future window covers), counting only frames whose horizon ends inside the episode.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from geomola.errors import ConfigError, InputError
from geomola.eval import code_motion as cm
from geomola.eval import codebook_stats as cs

EpisodeSet = Literal["all", "train", "val"]
CACHE_DIR = "inspect"
CONSISTENCY_DEFINITION = ("mean cosine similarity over all distinct pairs of unit end-effector translation "
                          "directions within a code, frames moving less than min_distance_m left out; "
                          "random: the same after a seeded permutation of the codes over frames")


@dataclass
class LoadedRun:
    """A pretraining run's frozen motion-latent model and what inspect-codes needs from its config."""

    path: Path
    step: int
    model: Any  # geomola.models.latent_model.LatentModel (duck-typed: encode_codes, predict_future, cfg)
    val_episodes: float = 0.1
    val_seed: int = 0
    stride: int = 1

    @property
    def cfg(self) -> Any:
        """The model's LatentModelConfig."""
        return self.model.cfg

    @property
    def window(self) -> int:
        """w: the number of future frames the model predicts."""
        return int(self.cfg.window)

    @property
    def num_codes(self) -> int:
        """Codebook size K."""
        return int(self.cfg.codebook.num_codes)

    @property
    def positions(self) -> int:
        """n_s: code positions per frame."""
        return int(self.cfg.encoder.n_queries)


def load_run(run_dir: str | Path, device: str | torch.device | None = None) -> LoadedRun:
    """Rebuild a `geomola pretrain` run's latent model at its latest checkpoint, frozen, in eval mode.

    Uses the pretraining module's own loader (`geomola.train.pretrain.load_latent_model`); the
    checkpoint step, the val split and the window stride come from the run's stage-latents folder.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(run_dir, "no such pretraining run folder")
    try:
        from geomola.train import pretrain
    except ModuleNotFoundError as exc:  # the pretraining module is not part of this build
        raise InputError(run_dir, f"cannot load a pretraining run: {exc}") from exc
    from geomola.train.checkpoint import resolve_checkpoint
    from geomola.train.config import load_run_config

    stage = run_dir / pretrain.LATENT_DIR
    if not stage.is_dir():
        raise InputError(run_dir, f"has no {pretrain.LATENT_DIR}/ folder: run `geomola pretrain --stage latents` first")
    cfg = load_run_config(stage)
    if not isinstance(cfg, pretrain.PretrainConfig):
        raise InputError(stage / "config.yaml", f"is a {cfg.kind!r} run, not a pretraining run")
    dev = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    ckpt = resolve_checkpoint(stage)
    match = re.fullmatch(r"step-(\d+)", ckpt.name)
    if match is None:
        raise InputError(ckpt, "checkpoint folder name is not step-N")
    model = pretrain.load_latent_model(run_dir, device=str(dev))
    model.requires_grad_(False)
    return LoadedRun(path=run_dir, step=int(match.group(1)), model=model, val_episodes=float(cfg.data.val_episodes),
                     val_seed=int(cfg.data.val_seed), stride=int(cfg.options.stride))


def select_episodes(n_episodes: int, which: EpisodeSet, val: float, seed: int) -> list[int]:
    """Episode indices of `which`: all, or the pretraining's own seeded train/val split."""
    from geomola.data.sampling import split_episodes

    if which == "all":
        return list(range(n_episodes))
    if which not in ("train", "val"):
        raise ConfigError(f"--episodes must be all, train or val, got {which!r}")
    train, held = split_episodes(n_episodes, val, seed)
    chosen = train if which == "train" else held
    if not chosen:
        raise ConfigError(f"the run's split (val={val}, seed={seed}) of {n_episodes} episodes has no {which} episodes")
    return chosen


def manifest_sha256(ds: Any) -> str:
    """SHA-256 of the dataset's manifest.json bytes: changes whenever the dataset is rewritten."""
    return hashlib.sha256((Path(ds.path) / "manifest.json").read_bytes()).hexdigest()


def cache_key(ds: Any, step: int) -> str:
    """Key of the assignment cache: dataset path + manifest hash + checkpoint step."""
    text = f"{Path(ds.path).resolve()}|{manifest_sha256(ds)}|{int(step)}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cache_path(run: LoadedRun, ds: Any) -> Path:
    """Where the assignments of `ds` under this run's checkpoint live."""
    return run.path / CACHE_DIR / f"codes-{cache_key(ds, run.step)}.npz"


def episode_offsets(ds: Any) -> np.ndarray:
    """Start of each episode in a flat all-frames array, and the total (len n_episodes + 1)."""
    return np.concatenate([[0], np.cumsum([r.length for r in ds.episodes])]).astype(np.int64)


def _read_cache(path: Path, ds: Any, run: LoadedRun) -> np.ndarray | None:
    """The cached (num_frames, n_s) codes (-1 = not encoded yet) or None when absent or for other data."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as f:
            codes, meta = f["codes"], json.loads(str(f["meta"]))
    except Exception:  # a damaged cache is derived data: encode again and overwrite it
        return None
    expected = (int(episode_offsets(ds)[-1]), run.positions)
    if codes.shape != expected or meta.get("manifest_sha256") != manifest_sha256(ds) or meta.get("step") != run.step:
        return None
    return codes.astype(np.int64)


def _write_cache(path: Path, codes: np.ndarray, ds: Any, run: LoadedRun) -> None:
    """Write the assignments atomically, with what they were computed from."""
    meta = {"dataset": str(Path(ds.path).resolve()), "manifest_sha256": manifest_sha256(ds), "step": run.step,
            "num_codes": run.num_codes, "positions": run.positions}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    dtype = np.int16 if run.num_codes < 2 ** 15 else np.int32
    np.savez(tmp, codes=codes.astype(dtype), meta=np.array(json.dumps(meta)))
    tmp.replace(path)


def first_instruction(ds: Any, episode: int) -> str:
    """The instruction every frame of an episode is encoded with: its first paraphrase (or the task name)."""
    rec = ds.episodes[episode]
    return rec.instructions[0] if rec.instructions else rec.task


def current_frame_batch(batch: dict, window: int, instructions: Sequence[str]) -> dict:
    """A window-1 FrameWindowDataset batch widened to the model's window (views, no copies) for `encode_codes`.

    The encoder reads only the current frame (the last past one); the other frames are repeats.
    """
    out = {}
    for key in ("rgb", "pointmap", "valid"):
        x = batch[f"{key}_past"]
        out[f"{key}_past"] = out[f"{key}_future"] = x.expand(x.shape[0], window, *x.shape[2:])
    out["instruction"] = list(instructions)
    out["lang_embedding"] = batch["lang_embedding"]
    return out


def encode_frames(run: LoadedRun, ds: Any, episodes: Sequence[int], batch_size: int = 32, num_workers: int = 0,
                  show_progress: bool = True, on_batch: Callable[[int], None] | None = None) -> dict[int, np.ndarray]:
    """Hard codes (length, n_s) of every frame of `episodes`, encoded in batches with a progress bar."""
    from torch.utils.data import DataLoader

    from geomola.data.windows import FrameWindowDataset, collate_windows
    from geomola.train.progress import Progress

    cfg = run.cfg
    windows = FrameWindowDataset(ds, episodes=list(episodes), window=1, cameras=list(cfg.cameras),
                                 image_size=tuple(cfg.image_size))
    loader = DataLoader(windows, batch_size=batch_size, shuffle=False, num_workers=num_workers,
                        collate_fn=collate_windows)
    first = {e: first_instruction(ds, e) for e in episodes}
    out = {e: np.full((ds.episodes[e].length, run.positions), -1, np.int64) for e in episodes}
    with Progress(len(windows), "encoding frames", enabled=show_progress) as bar:
        for batch in loader:
            eps, frames = batch["episode"].tolist(), batch["frame"].tolist()
            codes = run.model.encode_codes(current_frame_batch(batch, run.window, [first[e] for e in eps]))
            codes = codes.cpu().numpy()
            for e, t, c in zip(eps, frames, codes):
                out[e][t] = c
            bar.advance(len(eps))
            if on_batch is not None:
                on_batch(len(eps))
        bar.log({"frames": len(windows)})
    return out


def assignments(run: LoadedRun, ds: Any, episodes: Sequence[int], batch_size: int = 32, num_workers: int = 0,
                show_progress: bool = True) -> tuple[dict[int, np.ndarray], Path, int]:
    """Codes of every frame of `episodes`: read from the run's cache, encoding (and caching) what is missing.

    Returns per-episode codes, the cache file and the number of frames encoded now (0: all from cache).
    """
    path = cache_path(run, ds)
    offsets = episode_offsets(ds)
    flat = _read_cache(path, ds, run)
    if flat is None:
        flat = np.full((int(offsets[-1]), run.positions), -1, np.int64)
    missing = [e for e in episodes if (flat[offsets[e]:offsets[e + 1]] < 0).any()]
    encoded = 0
    if missing:
        new = encode_frames(run, ds, missing, batch_size, num_workers, show_progress)
        for e, codes in new.items():
            flat[offsets[e]:offsets[e + 1]] = codes
            encoded += len(codes)
        _write_cache(path, flat, ds, run)
    return {e: flat[offsets[e]:offsets[e + 1]] for e in episodes}, path, encoded


def frame_motions(ds: Any, episodes: Sequence[int], horizon: int) -> cm.FrameMotion:
    """End-effector motion of every frame of `episodes` over `horizon` frames, concatenated in episode order."""
    parts = []
    for e in episodes:
        ep = ds.episode(e)
        parts.append(cm.episode_motion(ep["ee_pose"], ep["gripper"], horizon))
    return cm.FrameMotion.concatenate(parts)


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

    report: Any  # geomola.schemas.inspect_report.InspectReport
    stats: cs.CodebookStats
    motion_positions: list[cm.LabelingMotion]
    motion_tuples: cm.LabelingMotion
    codes: np.ndarray  # (N, n_s) of the inspected frames, episode order
    encoded_now: int
    encode_seconds: float
    plots: list[Path] = field(default_factory=list)


def analyse(codes: np.ndarray, tasks: Sequence[str], motion: cm.FrameMotion, num_codes: int, top_k: int = 10,
            permutations: int = 5, seed: int = 0, min_distance: float = cm.MIN_DISTANCE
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
        positions.append(cm.labeling_motion(motion, codes[:, j], used, f"position {j}", 1, permutations, seed,
                                            min_distance))
    top = {i: [int(x) for x in uniq[i]] for i in range(min(top_k, len(uniq)))}
    tuples = cm.labeling_motion(motion, labels, top, "top tuples", 1, permutations, seed, min_distance)
    return stats, positions, tuples


def _labeling_dict(lab: cm.LabelingMotion) -> dict:
    """LabelingMotion as the report's dict."""
    return {"labeling": lab.labeling, "consistency": lab.consistency, "consistency_random": lab.consistency_random,
            "codes": [asdict(c) for c in lab.codes]}


def build_report(ds: Any, run: LoadedRun, which: EpisodeSet, episodes: Sequence[int], cache: Path,
                 stats: cs.CodebookStats, positions: list[cm.LabelingMotion], tuples: cm.LabelingMotion,
                 horizon: int, permutations: int, min_distance: float, transfer: dict | None = None,
                 plots: Sequence[Path] = ()) -> Any:
    """The validated `InspectReport` of one inspection."""
    from geomola.schemas.inspect_report import InspectReport

    frames = {t: int(np.asarray(h)[0].sum()) for t, h in stats.task_counts.items()}
    data = {
        "dataset": {"path": str(Path(ds.path).resolve()), "manifest_sha256": manifest_sha256(ds),
                    "source": ds.manifest.source, "num_episodes": len(ds)},
        "run": {"path": str(run.path.resolve()), "checkpoint_step": run.step, "num_codes": run.num_codes,
                "positions": run.positions, "window": run.window, "assignments": str(cache)},
        "episodes": which, "episode_indices": [int(e) for e in episodes],
        "codebook": {"num_frames": stats.num_frames, "positions": [asdict(p) for p in stats.positions],
                     "distinct_tuples": stats.distinct_tuples, "top_tuples": [asdict(t) for t in stats.top_tuples]},
        "tasks": {"names": stats.tasks, "frames": frames, "histograms": stats.task_counts,
                  "information": [asdict(t) for t in stats.task_information]},
        "motion": {"horizon": horizon, "frames": sum(c.count for c in positions[0].codes), "min_distance_m": min_distance, "consistency_definition": CONSISTENCY_DEFINITION,
                   "permutations": permutations, "positions": [_labeling_dict(p) for p in positions],
                   "tuples": _labeling_dict(tuples)},
        "transfer": transfer,
        "plots": [str(p) for p in plots],
    }
    return InspectReport.model_validate(_nan_to_none(data))


def parse_tuple(text: str, positions: int, num_codes: int) -> list[int]:
    """'1,1,5,7' or '[1, 1, 5, 7]' -> [1, 1, 5, 7], checked against n_s and the codebook size."""
    parts = [p for p in text.strip().strip("[]()").replace(" ", ",").split(",") if p]
    try:
        codes = [int(p) for p in parts]
    except ValueError:
        raise ConfigError(f"--transfer {text!r}: expected {positions} comma-separated code indices, e.g. 1,1,5,7") from None
    if len(codes) != positions or any(not 0 <= c < num_codes for c in codes):
        raise ConfigError(f"--transfer {text!r}: expected {positions} codes each in 0..{num_codes - 1}")
    return codes


def inspect_codes(data: str | Path, latents: str | Path | LoadedRun, which: EpisodeSet = "all",
                  json_path: str | Path | None = None, plots_dir: str | Path | None = None,
                  transfer: str | Sequence[int] | None = None, scenes: int = 4, batch_size: int = 32,
                  num_workers: int = 0, top_k: int = 10, permutations: int = 5, seed: int = 0,
                  min_distance: float = cm.MIN_DISTANCE, transfer_steps: int | None = None,
                  show_progress: bool = True) -> Inspection:
    """Encode (or read back) the codes of the chosen episodes and compute the whole report."""
    from geomola.data.dataset import open_dataset

    ds = open_dataset(data)
    run = latents if isinstance(latents, LoadedRun) else load_run(latents)
    episodes = select_episodes(len(ds), which, run.val_episodes, run.val_seed)
    t0 = time.perf_counter()
    per_ep, cache, encoded = assignments(run, ds, episodes, batch_size, num_workers, show_progress)
    seconds = time.perf_counter() - t0
    codes = np.concatenate([per_ep[e] for e in episodes])
    tasks = np.concatenate([[ds.episodes[e].task] * ds.episodes[e].length for e in episodes])
    horizon = run.window * run.stride
    motion = frame_motions(ds, episodes, horizon)
    stats, positions, tuples = analyse(codes, tasks, motion, run.num_codes, top_k, permutations, seed, min_distance)

    transfer_dict = None
    plots: list[Path] = []
    if transfer is not None:
        from geomola.eval.transfer import transfer_tuple

        text = transfer if isinstance(transfer, str) else ",".join(str(int(c)) for c in transfer)
        tup = parse_tuple(text, run.positions, run.num_codes)
        out_dir = Path(plots_dir) if plots_dir is not None else run.path / CACHE_DIR
        png = out_dir / f"transfer-{'-'.join(map(str, tup))}.png"
        res = transfer_tuple(run, ds, episodes, tup, scenes, png, steps=transfer_steps, seed=seed)
        transfer_dict = res.as_dict()
        plots.append(png)
    if plots_dir is not None:
        from geomola.eval import plots as pl

        pdir = Path(plots_dir)
        plots += [pl.plot_usage(stats, pdir / "code_usage.png"), pl.plot_task_heatmap(stats, pdir / "task_codes.png"),
                  pl.plot_code_motion(positions + [tuples], pdir / "code_motion.png")]
    report = build_report(ds, run, which, episodes, cache, stats, positions, tuples, horizon, permutations,
                          min_distance, transfer_dict, plots)
    if json_path is not None:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(report.model_dump_json(indent=2))
        tmp.replace(path)
    return Inspection(report, stats, positions, tuples, codes, encoded, seconds, plots)
