"""Encoding a dataset's frames into motion-latent codes with a pretraining run's frozen encoder +
codebook, and the code cache.

Assignments (the hard code tuple of every frame) are cached in the run folder,
`RUN/inspect/codes-<key>.npz`, keyed by the dataset's resolved path, the SHA-256 of its
manifest and the checkpoint step; a re-run on the same data and checkpoint reads them back and
only encodes episodes not yet in the file. Used by `geomola train-policy`, `geomola evaluate`,
the webdataset export and `geomola inspect-codes` alike.

Which instruction: every frame is encoded with its episode's first instruction paraphrase (so
a frame's codes do not depend on which paraphrase a sample drew, nor on which episodes are
encoded); `geomola.Policy.act` encodes with the instruction it is given, which for a training
episode is that same first paraphrase (see `first_instruction`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from torch.utils.data import DataLoader

from geomola.data.dataset import Dataset
from geomola.data.windows import FrameWindowDataset, collate_windows
from geomola.runs.latent_run import LoadedRun
from geomola.runs.layout import INSPECT_DIR
from geomola.runs.progress import Progress

CACHE_DIR = INSPECT_DIR


def manifest_sha256(ds: Dataset) -> str:
    """SHA-256 of the dataset's manifest.json bytes: changes whenever the dataset is rewritten."""
    return hashlib.sha256((Path(ds.path) / "manifest.json").read_bytes()).hexdigest()


def cache_key(ds: Dataset, step: int) -> str:
    """Key of the assignment cache: dataset path + manifest hash + checkpoint step."""
    text = f"{Path(ds.path).resolve()}|{manifest_sha256(ds)}|{int(step)}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cache_path(run: LoadedRun, ds: Dataset) -> Path:
    """Where the assignments of `ds` under this run's checkpoint live."""
    return run.path / CACHE_DIR / f"codes-{cache_key(ds, run.step)}.npz"


def episode_offsets(ds: Dataset) -> np.ndarray:
    """Start of each episode in a flat all-frames array, and the total (len n_episodes + 1)."""
    return np.concatenate([[0], np.cumsum([r.length for r in ds.episodes])]).astype(np.int64)


def _read_cache(path: Path, ds: Dataset, run: LoadedRun) -> np.ndarray | None:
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
    own = ds.statistics.scene_bounds  # caches written before the bounds were recorded used the dataset's own box
    used = meta.get("pointmap_bounds", [*own.lo, *own.hi])
    if not np.allclose(used, pointmap_bounds(run), rtol=0, atol=1e-9):
        return None
    return codes.astype(np.int64)


def pointmap_bounds(run: LoadedRun) -> list[float]:
    """The scene box (lo then hi) the run's encoder normalises pointmaps by: its pretraining data's."""
    return [float(v) for v in (*run.cfg.bounds_lo, *run.cfg.bounds_hi)]


def _write_cache(path: Path, codes: np.ndarray, ds: Dataset, run: LoadedRun) -> None:
    """Write the assignments atomically, with what they were computed from."""
    meta = {
        "dataset": str(Path(ds.path).resolve()),
        "manifest_sha256": manifest_sha256(ds),
        "step": run.step,
        "num_codes": run.num_codes,
        "positions": run.positions,
        "pointmap_bounds": pointmap_bounds(run),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    dtype = np.int16 if run.num_codes < 2**15 else np.int32
    np.savez(tmp, codes=codes.astype(dtype), meta=np.array(json.dumps(meta)))
    tmp.replace(path)


def first_instruction(ds: Dataset, episode: int) -> str:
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


def encode_frames(
    run: LoadedRun,
    ds: Dataset,
    episodes: Sequence[int],
    batch_size: int = 32,
    num_workers: int = 0,
    show_progress: bool = True,
    on_batch: Callable[[int], None] | None = None,
) -> dict[int, np.ndarray]:
    """Hard codes (length, n_s) of every frame of `episodes`, encoded in batches with a progress bar."""
    cfg = run.cfg
    windows = FrameWindowDataset(  # normalised as in pretraining (its box may span more datasets than `ds`)
        ds,
        episodes=list(episodes),
        window=1,
        cameras=list(cfg.cameras),
        image_size=tuple(cfg.image_size),
        bounds=(cfg.bounds_lo, cfg.bounds_hi),
    )
    loader = DataLoader(
        windows, batch_size=batch_size, shuffle=False, num_workers=num_workers, collate_fn=collate_windows
    )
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


def assignments(
    run: LoadedRun,
    ds: Dataset,
    episodes: Sequence[int],
    batch_size: int = 32,
    num_workers: int = 0,
    show_progress: bool = True,
) -> tuple[dict[int, np.ndarray], Path, int]:
    """Codes of every frame of `episodes`: read from the run's cache, encoding (and caching) what is missing.

    Returns per-episode codes, the cache file and the number of frames encoded now (0: all from cache).
    """
    path = cache_path(run, ds)
    offsets = episode_offsets(ds)
    flat = _read_cache(path, ds, run)
    if flat is None:
        flat = np.full((int(offsets[-1]), run.positions), -1, np.int64)
    missing = [e for e in episodes if (flat[offsets[e] : offsets[e + 1]] < 0).any()]
    encoded = 0
    if missing:
        new = encode_frames(run, ds, missing, batch_size, num_workers, show_progress)
        for e, codes in new.items():
            flat[offsets[e] : offsets[e + 1]] = codes
            encoded += len(codes)
        _write_cache(path, flat, ds, run)
    return {e: flat[offsets[e] : offsets[e + 1]] for e in episodes}, path, encoded
