"""`geomola validate`: check every record against the schema and every array for soundness."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from geomola.data.array_checks import checksum_note as array_checksum_note
from geomola.data.array_checks import corrupt_arrays
from geomola.data.camera_storage import geometry_array, geometry_shape
from geomola.data.dataset import MANIFEST_NAME, Dataset
from geomola.errors import GeomolaError
from geomola.geometry import is_rigid
from geomola.schemas.models import Manifest, ShardMeta

MAX_NAN_FRACTION = 0.98  # a pointmap with more invalid pixels than this is almost surely broken


@dataclass
class Problem:
    """One thing wrong with a dataset, located by file (and episode where it applies)."""

    where: str
    problem: str

    def __str__(self) -> str:
        return f"{self.where}: {self.problem}"


def validate_dataset(root: Path) -> list[Problem]:
    """All problems found in the dataset at `root` (empty list: the dataset is sound)."""
    root = Path(root)
    problems: list[Problem] = []
    manifest_path = root / MANIFEST_NAME
    try:
        Manifest.model_validate(json.loads(manifest_path.read_text()))
    except FileNotFoundError:
        return [Problem(str(root), f"{MANIFEST_NAME} is missing: not a GeoMoLa dataset")]
    except (json.JSONDecodeError, ValidationError) as exc:
        return [Problem(str(manifest_path), f"does not match the manifest schema: {exc}")]
    try:
        ds = Dataset(root)
    except GeomolaError as exc:
        return [Problem(str(root), str(exc))]
    problems += _check_shards(ds)
    corrupt, bad = corrupt_arrays(ds)  # reads every chunk of every array (RGB too), checking its crc32c
    problems += [Problem(where, problem) for where, problem in corrupt]
    for rec in ds.episodes:
        problems += _check_episode(ds, rec.index, bad)
    total = sum(r.length for r in ds.episodes)
    if total != ds.manifest.num_frames:
        problems.append(
            Problem(str(manifest_path), f"num_frames is {ds.manifest.num_frames} but the episodes hold {total}")
        )
    if len(ds.episodes) != ds.manifest.num_episodes:
        problems.append(
            Problem(
                str(manifest_path), f"num_episodes is {ds.manifest.num_episodes} but the shards hold {len(ds.episodes)}"
            )
        )
    return problems


def checksum_note(root: Path) -> str | None:
    """A sentence when the dataset at `root` has arrays without chunk checksums (written before schema 1.1),
    None when all have them or the dataset cannot be opened (then `validate_dataset` says why)."""
    try:
        return array_checksum_note(Dataset(root))
    except GeomolaError:
        return None


def _check_shards(ds: Dataset) -> list[Problem]:
    """Shard attributes against the schema, and episode bounds against the array lengths."""
    problems = []
    expected_start = 0
    for i, info in enumerate(ds.manifest.shards):
        where = str(ds.path / info.path)
        reader = ds.shard(i)
        try:
            ShardMeta.model_validate(reader.group.attrs["geomola"])
        except ValidationError as exc:
            problems.append(Problem(where, f"episode records do not match the schema: {exc}"))
        if info.episode_start != expected_start:
            problems.append(Problem(where, f"episode range starts at {info.episode_start}, expected {expected_start}"))
        expected_start = info.episode_end
        cursor = 0
        for rec in reader.meta.episodes:
            if rec.frame_start != cursor:
                problems.append(
                    Problem(
                        where,
                        f"episode {rec.index} starts at frame {rec.frame_start}, expected {cursor} (gap or overlap)",
                    )
                )
            cursor = rec.frame_start + rec.length
        if cursor != reader.meta.num_frames:
            problems.append(Problem(where, f"episodes cover {cursor} frames, the shard says {reader.meta.num_frames}"))
        names = ["ee_pose", "gripper", "gripper_raw", "joints"]
        for cam in ds.manifest.cameras:
            names += [f"cameras/{cam.name}/{f}" for f in ("rgb", "intrinsics", "extrinsics")]
            names += [geometry_array(cam)] if cam.has_depth else []
        names += [f"extras/{e}" for e in ds.manifest.extras]
        for name in names:
            if not reader.has(name):
                problems.append(Problem(where, f"array {name} is missing"))
            elif reader.array(name).shape[0] != reader.meta.num_frames:
                problems.append(
                    Problem(
                        where, f"array {name} has {reader.array(name).shape[0]} rows, expected {reader.meta.num_frames}"
                    )
                )
    return problems


def _expected_shapes(ds: Dataset) -> dict[str, tuple[tuple[int, ...], str]]:
    """Per-frame shape and dtype of every array the manifest promises."""
    m = ds.manifest
    shapes = {
        "ee_pose": ((m.n_arms, 7), "float32"),
        "gripper": ((m.n_arms,), "float32"),
        "joints": ((m.joint_dim,), "float32"),
    }
    for cam in m.cameras:
        shapes[f"cameras/{cam.name}/rgb"] = ((cam.height, cam.width, 3), "uint8")
        shapes[f"cameras/{cam.name}/intrinsics"] = ((3, 3), "float32")
        shapes[f"cameras/{cam.name}/extrinsics"] = ((4, 4), "float32")
        if cam.has_depth:
            shapes[geometry_array(cam)] = (geometry_shape(cam), "float16")
    for name, shape in m.extras.items():
        shapes[f"extras/{name}"] = (tuple(shape), "float32")
    return shapes


def _check_episode(ds: Dataset, index: int, unreadable: set[tuple[int, str]] = frozenset()) -> list[Problem]:
    """Shapes, dtypes, NaN fraction, rigid extrinsics, unit quaternions, keypose range (the values of
    `unreadable` (shard, array) pairs, already reported as corrupt, are not checked)."""
    ep = ds.episode(index)
    where = f"{ds.path / ds.manifest.shards[ep.record.shard].path} episode {index} ({ep.record.source_path})"
    problems = []
    reader = ds.shard(ep.record.shard)
    for name, (shape, dtype) in _expected_shapes(ds).items():
        if not reader.has(name):
            continue  # reported per shard
        arr = reader.array(name)
        if tuple(arr.shape[1:]) != shape or str(arr.dtype) != dtype:
            problems.append(Problem(where, f"{name} is {tuple(arr.shape[1:])} {arr.dtype}, expected {shape} {dtype}"))
    corrupt = {name for shard, name in unreadable if shard == ep.record.shard}
    try:
        for cam in ds.manifest.cameras:
            if corrupt & {f"cameras/{cam.name}/{f}" for f in ("extrinsics", "intrinsics", "pointmap", "depth")}:
                continue
            E = ep.extrinsics(cam.name)
            if not cam.has_depth and np.isnan(E).all() and np.isnan(ep.intrinsics(cam.name)).all():
                continue  # an RGB-only camera without a camera model (LeRobot --rgb-only, uncalibrated)
            bad = np.flatnonzero(~np.asarray(is_rigid(E.astype(np.float64), atol=1e-3)))
            if bad.size:
                problems.append(
                    Problem(
                        where,
                        f"camera {cam.name}: extrinsics of {bad.size} frame(s) are not rigid transforms (first: frame {bad[0]})",
                    )
                )
            K = ep.intrinsics(cam.name)
            if np.any(K[:, 0, 0] <= 0) or np.any(K[:, 1, 1] <= 0):
                problems.append(
                    Problem(where, f"camera {cam.name}: focal lengths must be positive (OpenCV convention)")
                )
            if cam.has_depth:
                frac = float(np.isnan(ep.pointmap(cam.name)[..., 0]).mean())
                if frac > MAX_NAN_FRACTION:
                    problems.append(Problem(where, f"camera {cam.name}: {frac:.1%} of pointmap pixels are NaN"))
        pose = None if "ee_pose" in corrupt else ep["ee_pose"]
        if pose is not None and not np.all(np.isfinite(pose)):
            problems.append(Problem(where, "ee_pose holds non-finite values"))
        norms = None if pose is None else np.linalg.norm(pose[..., 3:7], axis=-1)
        if norms is not None and np.any(np.abs(norms - 1.0) > 1e-2):
            problems.append(
                Problem(where, f"ee_pose quaternions are not unit length (max deviation {np.abs(norms - 1).max():.3g})")
            )
        g = None if "gripper" in corrupt else ep["gripper"]
        if g is not None and np.any((g < 0) | (g > 1)):
            problems.append(Problem(where, "gripper values outside [0, 1] (1 open, 0 closed)"))
    except GeomolaError as exc:
        problems.append(Problem(where, str(exc)))
    kp = ep.keyposes
    if kp.size and (kp.min() < 0 or kp.max() >= ep.length):
        problems.append(Problem(where, f"keyposes {kp.tolist()} outside 0..{ep.length - 1}"))
    if kp.size and np.any(np.diff(kp) <= 0):
        problems.append(Problem(where, f"keyposes {kp.tolist()} are not strictly increasing"))
    return problems
