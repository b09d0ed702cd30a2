"""Write the samples of a random-access sampler as webdataset tar shards (for many nodes / object storage).

Layout of an export folder WDS:
  WDS/train-000000.tar, train-000001.tar, ...   one tar per shard, entries `KEY.NAME.npy` + `KEY.meta.json`
  WDS/val-000000.tar, ...                       the held-out episodes' samples (when there are any)
  WDS/index.json                                format, kind, options, per split: shard names and sample counts,
                                                and every sample field's kind, dtype and shape (checked on read)
  WDS/manifest.json, WDS/statistics.json        the source dataset's manifest and statistics
  WDS/episodes.json [, lang_embeddings.npy]     episode records (tasks, instructions, keyposes, lengths)

Each shard is written under a temporary name and renamed into place when complete, so a shard
that exists is whole; an interrupted export run again with the same options skips those shards.
Samples are written in a seeded random order (shards then mix episodes, so a small shuffle buffer
at read time suffices). The shard boundaries come from the size of the first encoded sample and
`shard_bytes`, fixed in a plan file on the first run so that a resumed export cuts the same shards.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import re
import shutil
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.data import Dataset as TorchDataset

from geomola.data.wds_checks import written_fields
from geomola.data.wds_codec import encode_sample, webdataset
from geomola.errors import ConfigError, InputError

INDEX_NAME = "index.json"
FORMAT = "geomola-webdataset"
VERSION = 1
TAR_BLOCK = 512

_UNITS = {
    "": 1,
    "b": 1,
    "k": 10**3,
    "kb": 10**3,
    "m": 10**6,
    "mb": 10**6,
    "g": 10**9,
    "gb": 10**9,
    "t": 10**12,
    "tb": 10**12,
    "kib": 2**10,
    "mib": 2**20,
    "gib": 2**30,
    "tib": 2**40,
}


def parse_bytes(text: str | int) -> int:
    """'1GB' -> 10**9, '200MB' -> 2 * 10**8, '512MiB' -> 2**29, '1e6' or 4096 -> bytes (positive)."""
    if isinstance(text, int):
        value = text
    else:
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:e[0-9]+)?)\s*([a-z]*)\s*", str(text).lower())
        if not m or m.group(2) not in _UNITS:
            raise ConfigError(
                f"size {text!r}: expected a number with an optional unit (B, KB, MB, GB, TB, KiB, MiB, GiB), e.g. 1GB"
            )
        value = int(float(m.group(1)) * _UNITS[m.group(2)])
    if value <= 0:
        raise ConfigError(f"size {text!r} must be positive")
    return value


def shard_name(split: str, k: int) -> str:
    """File name of shard k of a split: NAME-%06d.tar."""
    return f"{split}-{k:06d}.tar"


def entry_bytes(members: Mapping[str, bytes]) -> int:
    """Bytes one sample takes in a tar: a 512-byte header per member plus its data padded to 512."""
    return sum(TAR_BLOCK + math.ceil(len(v) / TAR_BLOCK) * TAR_BLOCK for v in members.values())


def _atomic_json(path: Path, obj: Any) -> None:
    """Write JSON under a temporary name, then rename it into place."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)


def write_shard(dataset: TorchDataset, indices: np.ndarray, path: Path) -> int:
    """Write `dataset[i]` for i in `indices` as one tar at `path` (temp name + rename); returns its bytes."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        with webdataset().TarWriter(f, encoder=False, mtime=0.0) as writer:
            for i in indices:
                writer.write({"__key__": f"{int(i):09d}", **encode_sample(dataset[int(i)])})
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path.stat().st_size


@dataclass
class SplitPlan:
    """Which samples go to which shard of one split (recorded so that a resumed export cuts the same)."""

    split: str
    n_samples: int
    samples_per_shard: int
    seed: int
    shuffle: bool

    def order(self) -> np.ndarray:
        """The write order of sample indices: a seeded permutation, or 0..n-1."""
        if not self.shuffle:
            return np.arange(self.n_samples)
        return np.random.default_rng(self.seed).permutation(self.n_samples)

    def shards(self) -> list[tuple[str, np.ndarray]]:
        """(file name, sample indices) of every shard."""
        order, n = self.order(), self.samples_per_shard
        return [(shard_name(self.split, k), order[s : s + n]) for k, s in enumerate(range(0, self.n_samples, n))]


def _plan(
    dataset: TorchDataset, out: Path, split: str, shard_bytes: int, seed: int, shuffle: bool, options: Mapping[str, Any]
) -> SplitPlan:
    """Load the plan of an interrupted export (checking the options match) or make a new one."""
    plan_path = out / f".{split}-plan.json"
    n = len(dataset)
    if plan_path.is_file():
        saved = json.loads(plan_path.read_text())
        if saved.get("options") != json.loads(json.dumps(options)) or saved["n_samples"] != n:
            raise ConfigError(
                f"{out}: holds an unfinished export with other options ({saved.get('options')}, "
                f"{saved['n_samples']} samples); remove it or choose another folder"
            )
        return SplitPlan(split, n, int(saved["samples_per_shard"]), int(saved["seed"]), bool(saved["shuffle"]))
    if (out / INDEX_NAME).is_file():
        done = read_index(out)
        if done.get("options") != json.loads(json.dumps(options)):
            raise ConfigError(
                f"{out}: already holds an export with other options ({done.get('options')}); "
                "remove it or choose another folder"
            )
        had = done["splits"].get(split, {}).get("samples", n)
        if had != n:
            raise ConfigError(
                f"{out}: already holds an export whose {split} split has {had} samples, the dataset now "
                f"gives {n}; remove it or choose another folder"
            )
    elif any(out.glob(f"{split}-*.tar")):
        raise ConfigError(
            f"{out}: holds {split}-*.tar shards but no export plan or {INDEX_NAME}; "
            "remove them or choose another folder"
        )
    first = SplitPlan(split, n, 1, seed, shuffle).order()[0]
    per = max(1, (shard_bytes - 2 * 10240) // entry_bytes(encode_sample(dataset[int(first)])))  # less the tar trailer
    plan = SplitPlan(split, n, int(min(per, n)), seed, shuffle)
    _atomic_json(
        plan_path,
        {
            "options": options,
            "n_samples": n,
            "samples_per_shard": plan.samples_per_shard,
            "seed": seed,
            "shuffle": shuffle,
        },
    )
    return plan


_FORKED: dict[str, TorchDataset] = {}


def _child_init() -> None:
    """One thread per writer process (as DataLoader workers do): N processes, not N x cores threads."""
    import cv2
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def _write_forked(split: str, indices: np.ndarray, path: str) -> int:
    """Worker-process side of a parallel export: the dataset came with the fork."""
    return write_shard(_FORKED[split], indices, Path(path))


def export_split(
    dataset: TorchDataset,
    out: str | Path,
    split: str = "train",
    shard_bytes: int = 10**9,
    *,
    seed: int = 0,
    shuffle: bool = True,
    options: Mapping[str, Any] | None = None,
    workers: int = 0,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Write every sample of map-style `dataset` as shards `split-%06d.tar` in `out`; returns the split's index.

    Complete shards already in `out` (from an interrupted run with the same options) are kept.
    `workers` > 0 writes shards in that many forked processes. `progress(n)` is called with the
    number of samples of each finished (or skipped) shard.
    """
    if len(dataset) == 0:
        raise ConfigError(f"{out}: split {split!r} has no samples to export")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plan = _plan(dataset, out, split, shard_bytes, seed, shuffle, dict(options or {}))
    shards = plan.shards()
    todo = [(name, idx) for name, idx in shards if not (out / name).is_file()]
    for name, idx in shards:
        if (out / name).is_file() and progress:
            progress(len(idx))
    if workers > 0 and len(todo) > 1:
        _FORKED[split] = dataset
        try:
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=_child_init) as pool:
                futures = [(pool.submit(_write_forked, split, idx, str(out / name)), len(idx)) for name, idx in todo]
                for fut, n in futures:
                    fut.result()
                    if progress:
                        progress(n)
        finally:
            _FORKED.pop(split, None)
    else:
        for name, idx in todo:
            write_shard(dataset, idx, out / name)
            if progress:
                progress(len(idx))
    return {
        "samples": plan.n_samples,
        "samples_per_shard": plan.samples_per_shard,
        "fields": written_fields(out / shards[0][0]),  # what readers check every sample against
        "shards": [
            {"name": name, "samples": int(len(idx)), "bytes": (out / name).stat().st_size} for name, idx in shards
        ],
    }


def write_index(
    out: str | Path,
    kind: str,
    splits: Mapping[str, Mapping[str, Any]],
    options: Mapping[str, Any],
    source: str | Path | None = None,
) -> dict[str, Any]:
    """Write WDS/index.json (and copy the source dataset's manifest and statistics beside it); returns the index."""
    out = Path(out)
    index = {
        "format": FORMAT,
        "version": VERSION,
        "kind": kind,
        "options": dict(options),
        "source": None if source is None else str(source),
        "splits": {k: dict(v) for k, v in splits.items()},
    }
    if source is not None:
        manifest = Path(source) / "manifest.json"
        tmp = out / ".manifest.json.tmp"
        shutil.copyfile(manifest, tmp)
        os.replace(tmp, out / "manifest.json")
        stats = json.loads(manifest.read_text()).get("statistics")
        _atomic_json(out / "statistics.json", stats)
    _atomic_json(out / INDEX_NAME, index)
    for split in splits:
        (out / f".{split}-plan.json").unlink(missing_ok=True)
    return index


def read_index(path: str | Path) -> dict[str, Any]:
    """Parse WDS/index.json (a folder or the file itself), with an error naming the file on any problem."""
    path = Path(path)
    file = path / INDEX_NAME if path.is_dir() else path
    if not file.is_file():
        raise InputError(path, f"not a webdataset export: {INDEX_NAME} is missing (run `geomola export webdataset`)")
    try:
        index = json.loads(file.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(file, f"is not valid JSON ({exc})") from None
    if index.get("format") != FORMAT or "splits" not in index:
        raise InputError(file, f"is not a {FORMAT} index (format={index.get('format')!r})")
    return index


def export_training_samples(
    ds: Any,
    out: str | Path,
    kind: str,
    sets: Mapping[str, TorchDataset | None],
    shard_bytes: int = 10**9,
    *,
    options: Mapping[str, Any] | None = None,
    seed: int = 0,
    workers: int = 0,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Export the train/val samplers `sets` built over converted dataset `ds` for `kind`; returns the index.

    Writes every non-empty split's shards, then index.json, manifest.json, statistics.json,
    episodes.json (the episode records: tasks, instructions, keyposes) and, when the dataset
    stores sentence embeddings, lang_embeddings.npy (one row per episode) beside them.
    """
    out = Path(out)
    opts = {"kind": kind, "shard_bytes": int(shard_bytes), "seed": seed, **dict(options or {})}
    splits = {}
    for split, dataset in sets.items():
        if dataset is not None and len(dataset):
            splits[split] = export_split(
                dataset, out, split, shard_bytes, seed=seed, options=opts, workers=workers, progress=progress
            )
    if "train" not in splits:
        raise ConfigError(f"{ds.path}: the {kind} sampler yields no training samples; nothing to export")
    _atomic_json(out / "episodes.json", [rec.model_dump(mode="json") for rec in ds.episodes])
    embeddings = [ds.episode(i).lang_embedding for i in range(len(ds))]
    if any(e is not None for e in embeddings):  # e.g. CALVIN's sentence embeddings, for model set-up
        dim = next(np.asarray(e).shape[-1] for e in embeddings if e is not None)
        table = np.stack([np.zeros(dim, np.float32) if e is None else np.asarray(e, np.float32) for e in embeddings])
        with open(out / ".lang_embeddings.npy.tmp", "wb") as f:
            np.save(f, table, allow_pickle=False)
        os.replace(out / ".lang_embeddings.npy.tmp", out / "lang_embeddings.npy")
    return write_index(out, kind, splits, opts, ds.path)
