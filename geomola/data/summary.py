"""What a dataset holds, as a plain dict: the data behind `geomola info`."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from geomola.data.dataset import Dataset


def folder_size(path: Path) -> int:
    """Bytes on disk under `path`."""
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


def dataset_summary(ds: Dataset) -> dict:
    """Tasks, episodes, frames, cameras, keyposes per episode, instructions and size on disk."""
    tasks: dict[str, dict] = {}
    for rec in ds.episodes:
        t = tasks.setdefault(rec.task, {"episodes": 0, "frames": 0, "keyposes": [], "instructions": Counter()})
        t["episodes"] += 1
        t["frames"] += rec.length
        t["keyposes"].append(len(rec.keyposes))
        t["instructions"].update(rec.instructions)
    m = ds.manifest
    return {
        "path": str(ds.path),
        "source": m.source,
        "schema_version": m.schema_version,
        "fps": m.fps,
        "n_arms": m.n_arms,
        "episodes": m.num_episodes,
        "frames": m.num_frames,
        "cameras": [
            {"name": c.name, "height": c.height, "width": c.width, "depth": c.has_depth, "geometry": c.geometry}
            for c in m.cameras
        ],
        "keypose_method": m.keypose_method.model_dump(),
        "shards": len(m.shards),
        "skipped": [s.model_dump() for s in m.skipped],
        "size_bytes": folder_size(ds.path),
        "workspace_bounds": m.statistics.workspace_bounds.model_dump(),
        "tasks": {
            name: {
                "episodes": t["episodes"],
                "frames": t["frames"],
                "keyposes_per_episode": float(np.mean(t["keyposes"])) if t["keyposes"] else 0.0,
                "instructions": [s for s, _ in t["instructions"].most_common()],
            }
            for name, t in sorted(tasks.items())
        },
    }
