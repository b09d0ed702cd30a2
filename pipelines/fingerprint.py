"""Fingerprints of raw episode inputs (file names, sizes, mtimes), so a resume notices changed files.

A conversion records one fingerprint per episode in its plan; a resumed run compares them and
converts again every completed shard holding an episode whose files changed since the kill.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from pathlib import Path

from geomola.pipelines.base import EpisodeInput, Source


def _walk(path: Path) -> list[Path]:
    """`path` itself when a file, else every file below it, sorted."""
    if not path.is_dir():
        return [path]
    found = []
    for root, dirs, files in os.walk(path):
        dirs.sort()
        found.extend(Path(root) / f for f in sorted(files))
    return found


def episode_files(source: Source, item: EpisodeInput) -> Iterable[Path]:
    """The raw files of an episode: the source's own `input_files(item)`, else everything at item.path."""
    own = getattr(source, "input_files", None)
    return own(item) if own is not None else _walk(Path(item.path))


def fingerprint(files: Iterable[Path]) -> str:
    """A digest of the files' names, sizes and modification times (a missing file counts too)."""
    h = hashlib.sha1()
    for f in files:
        try:
            st = os.stat(f)
            h.update(f"{f}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
        except OSError:
            h.update(f"{f}\0missing\n".encode())
    return h.hexdigest()


def input_fingerprints(source: Source, items: list[EpisodeInput]) -> dict[str, str]:
    """{episode key: fingerprint of its raw files}."""
    return {it.key: fingerprint(episode_files(source, it)) for it in items}


def changed_shards(shards: list[list[str]], before: dict[str, str], now: dict[str, str]) -> list[int]:
    """Indices of the shards holding an episode whose fingerprint differs between two plans."""
    return [i for i, keys in enumerate(shards) if any(before.get(k) != now.get(k) for k in keys)]
