"""`geomola export 3dda OUT DEST`: a converted dataset as 3D Diffuser Actor's packaged `.dat` episodes.

3D Diffuser Actor trains on `DEST/TASK+VARIATION/epN.dat`: `blosc.compress(pickle.dumps(episode))`
where episode is a list of six items over the K keyframe observations (frame 0 and every
keypose but the last, whose pose is only a target):
  0. frame ids: [0, ..., K-1]
  1. observations: float32 numpy (K, n_cameras, 2, 3, H, W): RGB in [-1, 1], then world XYZ
  2. actions: K torch (1, 8): the next keypose, xyz + quaternion xyzw + gripper (1 open)
  3. camera dicts: K {camera: (u, v)}: the gripper's pixel in each camera (camera order)
  4. grippers: K torch (1, 8): the current pose, same layout
  5. trajectories: K torch (N_i, 8): every frame's pose from keyframe i to keyframe i+1
Pixels without depth (NaN in the pointmap) are written as XYZ (0, 0, 0), which the reader maps
back to NaN. 3D Diffuser Actor is single-arm: datasets with two arms are refused.
`instructions.json` beside the task folders holds the instruction texts; 3D Diffuser Actor's
instructions.pkl holds CLIP text features instead, which it computes with its own script.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from geomola.data.dataset import Episode, open_dataset
from geomola.errors import ConfigError, InputError
from geomola.geometry import project_points

BLOSC_CNAME = b"blosclz"  # python-blosc's defaults, which 3D Diffuser Actor's packaging uses
BLOSC_LEVEL = 9


def blosc_compress(data: bytes) -> bytes:
    """Bytes compressed as one blosc1 buffer (what `blosc.compress` writes and `blosc.decompress` reads)."""
    from numcodecs import blosc

    return blosc.compress(data, BLOSC_CNAME, BLOSC_LEVEL, blosc.SHUFFLE)


def keyframes(ep: Episode) -> list[int]:
    """Frame 0 and the episode's keyposes (the last frame when it has none), ascending and distinct."""
    frames = sorted({0, *(int(k) for k in ep.keyposes)})
    return frames if len(frames) > 1 else sorted({0, ep.length - 1})


def _pixel(points: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> tuple[int, int]:
    """(u, v) integer pixel of a world point in a camera."""
    uv, _ = project_points(points[None], K, c2w)
    return int(np.round(uv[0, 0])), int(np.round(uv[0, 1]))


def episode_items(ep: Episode, cameras: Sequence[str]) -> list:
    """The six-item list 3D Diffuser Actor stores for one episode."""
    frames = keyframes(ep)
    state = ep.get("ee_state")[:, 0].astype(np.float32)  # (T, 8) single arm
    obs = []
    for t in frames[:-1]:
        views = []
        for cam in cameras:
            rgb = ep.rgb(cam, t).astype(np.float32) / 255.0 * 2.0 - 1.0
            pm = np.nan_to_num(ep.pointmap(cam, t), nan=0.0)
            views.append(np.stack([rgb.transpose(2, 0, 1), pm.transpose(2, 0, 1)]))
        obs.append(np.stack(views))
    k = len(frames) - 1
    cams = [
        {cam: _pixel(state[t, :3], ep.intrinsics(cam, t), ep.extrinsics(cam, t)) for cam in cameras}
        for t in frames[:-1]
    ]
    return [
        list(range(k)),
        np.stack(obs).astype(np.float32),
        [torch.from_numpy(state[frames[i + 1]][None].copy()) for i in range(k)],
        cams,
        [torch.from_numpy(state[frames[i]][None].copy()) for i in range(k)],
        [torch.from_numpy(state[frames[i] : frames[i + 1] + 1].copy()) for i in range(k)],
    ]


def export_3dda(
    out: str | Path,
    dest: str | Path,
    cameras: Sequence[str] | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, int]:
    """Write every episode of the dataset at `out` as DEST/TASK+VAR/epN.dat; returns files per task+variation."""
    ds = open_dataset(out)
    m = ds.manifest
    if m.n_arms != 1:
        raise ConfigError(f"{out}: 3D Diffuser Actor's .dat episodes hold one arm; this dataset has {m.n_arms}")
    cams = list(cameras) if cameras else ds.camera_names
    specs = {c.name: c for c in m.cameras}
    unknown = [c for c in cams if c not in specs]
    if unknown:
        raise ConfigError(f"unknown cameras {unknown}; the dataset has {ds.camera_names}")
    no_depth = [c for c in cams if not specs[c].has_depth]
    if no_depth:
        raise ConfigError(f"cameras {no_depth} have no pointmaps; 3D Diffuser Actor needs XYZ for every camera")
    if len({(specs[c].height, specs[c].width) for c in cams}) != 1:
        raise ConfigError(
            f"cameras {cams} differ in size; 3D Diffuser Actor stacks them: resize at conversion (--image-size)"
        )
    dest = Path(dest)
    if dest.exists():
        raise InputError(dest, "already exists; choose a new folder for the 3D Diffuser Actor episodes")
    tmp = dest.with_name(f"{dest.name}.tmp-{uuid.uuid4().hex[:8]}")
    counts: dict[str, int] = {}
    instructions: dict[str, dict[str, list[str]]] = {}
    try:
        for i in range(len(ds)):
            ep = ds.episode(i)
            taskvar = f"{ep.task}+{ep.record.variation or 0}"
            folder = tmp / taskvar
            folder.mkdir(parents=True, exist_ok=True)
            n = counts.get(taskvar, 0)
            (folder / f"ep{n}.dat").write_bytes(blosc_compress(pickle.dumps(episode_items(ep, cams))))
            counts[taskvar] = n + 1
            var = instructions.setdefault(ep.task, {}).setdefault(str(ep.record.variation or 0), [])
            var.extend(s for s in ep.instructions if s not in var)
            if progress:
                progress(1)
        (tmp / "instructions.json").write_text(json.dumps(instructions, indent=1))
        os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return counts
