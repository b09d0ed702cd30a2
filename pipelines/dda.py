"""3D Diffuser Actor's packaged `.dat` episodes (keyframe observations) into frames of the dataset contract.

The layout is described in `geomola.data.dda_export`. The inner pickle is read with the project's
restricted unpickler, extended only by the globals a pickled torch tensor needs; its storage bytes
go through `torch.load(weights_only=True)` rather than torch's own `_load_from_bytes` (which
unpickles with weights_only=False).

What the files allow: each converted frame is one keyframe observation (RGB, world XYZ), with the
pose there (`ee_pose`, `gripper`) and the next keypose as `extras/action`, so a keypose policy
can train on them. They hold no frames between keyframes (only poses, kept as the episode
record's `trajectory`), no joints, no timing and no camera model: the cameras are fitted to
each pointmap (a DLT, exact for back-projected depth), or taken from --calibration.
"""

from __future__ import annotations

import io
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from geomola.data.frames import CameraFrame, EpisodeMeta, Frame
from geomola.errors import InputError
from geomola.geometry.camera_fit import fit_pinhole
from geomola.pipelines.base import DatasetLayout, EpisodeInput, OpenedEpisode, frame_at
from geomola.pipelines.safe_pickle import RefusedGlobal, RestrictedUnpickler
from geomola.schemas.calibration import AlohaCalibration, load_calibration
from geomola.schemas.models import CameraSpec, KeyposeMethod

MAX_FIT_RMS = 0.5  # pixels: a fitted camera worse than this is not a pinhole back-projection
_EP = re.compile(r"ep(\d+)\.dat$")


def _storage_from_bytes(data: bytes) -> Any:
    """A pickled torch storage, read with torch's safe (weights-only) loader."""
    return torch.load(io.BytesIO(data), weights_only=True)


_TORCH_GLOBALS = {
    ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
    ("torch._utils", "_rebuild_tensor"): torch._utils._rebuild_tensor,
    ("torch.storage", "_load_from_bytes"): _storage_from_bytes,
    ("collections", "OrderedDict"): __import__("collections").OrderedDict,
    ("torch", "Size"): torch.Size,
}


class DatUnpickler(RestrictedUnpickler):
    """The restricted unpickler plus torch tensors (rebuilt from weights-only storages)."""

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _TORCH_GLOBALS:
            return _TORCH_GLOBALS[(module, name)]
        return super().find_class(module, name)


def read_dat(path: Path) -> list:
    """The episode list of a `.dat` file; InputError naming the file and the problem."""
    from numcodecs import blosc

    path = Path(path)
    try:
        raw = blosc.decompress(path.read_bytes())
    except FileNotFoundError:
        raise InputError(path, "file is missing") from None
    except Exception as exc:  # noqa: BLE001 - blosc raises RuntimeError/ValueError on bad buffers
        raise InputError(path, f"is not a blosc-compressed buffer ({type(exc).__name__}: {exc})") from None
    try:
        episode = DatUnpickler(io.BytesIO(raw)).load()
    except RefusedGlobal as exc:
        raise InputError(path, str(exc)) from None
    except Exception as exc:  # noqa: BLE001 - truncated pickles raise many types
        raise InputError(path, f"cannot be unpickled ({type(exc).__name__}: {exc})") from None
    return _check(episode, path)


def _array(x: Any) -> np.ndarray:
    return x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _check(ep: Any, path: Path) -> list:
    """The episode list with items 1, 2 and 4 checked against each other."""
    if not isinstance(ep, (list, tuple)) or len(ep) < 5:
        raise InputError(
            path,
            f"holds a {type(ep).__name__} of {len(ep) if hasattr(ep, '__len__') else '?'} items; expected 3D Diffuser Actor's list of 6 (frame ids, observations, actions, camera dicts, grippers, trajectories)",
        )
    obs = _array(ep[1])
    if obs.ndim != 6 or obs.shape[2:4] != (2, 3):
        raise InputError(path, f"observations have shape {obs.shape}, expected (frames, cameras, 2, 3, H, W)")
    k = len(obs)
    for item, what in ((2, "actions"), (4, "grippers")):
        poses = [_array(p).reshape(-1) for p in ep[item]]
        if len(poses) != k or any(p.shape != (8,) for p in poses):
            raise InputError(
                path,
                f"{what} must be {k} poses of 8 values (xyz, quaternion xyzw, gripper); got {[p.shape for p in poses][:3]}",
            )
    return list(ep)


@dataclass
class _Context:
    """What decode_frames needs for one episode (picklable)."""

    path: str
    cameras: list[str]
    calib: dict[str, tuple[np.ndarray, np.ndarray]]
    ee_pose: np.ndarray
    gripper: np.ndarray
    gripper_raw: np.ndarray
    joints: np.ndarray
    extras: dict[str, np.ndarray]


class DDASource:
    """The 3D Diffuser Actor `.dat` reader of the conversion driver."""

    name = "3dda"

    def __init__(self, cameras: Sequence[str] | None = None, calibration: str | Path | AlohaCalibration | None = None):
        self.cameras = tuple(cameras) if cameras else None
        self.calibration_path = (
            None if calibration is None or isinstance(calibration, AlohaCalibration) else Path(calibration)
        )
        self.calibration = calibration if isinstance(calibration, AlohaCalibration) else None
        self._layout: DatasetLayout | None = None

    def options(self) -> dict[str, Any]:
        """Options recorded in the manifest."""
        return {
            "cameras": list(self.cameras) if self.cameras else None,
            "calibration": str(self.calibration_path) if self.calibration_path else None,
            "calibration_data": self.calibration.model_dump(mode="json", exclude_none=True)
            if self.calibration
            else None,
        }

    def discover(self, raw: Path) -> list[EpisodeInput]:
        """Every TASK+VAR/epN.dat under RAW (or RAW itself), by task, variation and episode number."""
        raw = Path(raw)
        if self.calibration is None and self.calibration_path is not None:
            self.calibration = load_calibration(self.calibration_path)
        files = [raw] if raw.is_file() else [p for p in raw.rglob("*.dat") if p.is_file()]
        items = []
        for f in files:
            task, _, var = f.parent.name.rpartition("+")
            if not task or not var.isdigit():
                task, var = f.parent.name, "0"
            m = _EP.search(f.name)
            items.append((task, int(var), int(m.group(1)) if m else 0, f))
        items.sort(key=lambda x: (x[0], x[1], x[2], x[3].name))
        root = raw.parent if raw.is_file() else raw
        return [
            EpisodeInput(key=f.relative_to(root).as_posix(), path=str(f), info={"task": t, "variation": v})
            for t, v, _, f in items
        ]

    def open_episode(self, item: EpisodeInput) -> OpenedEpisode:
        """Read the file, its poses and its cameras (fitted to the first keyframe's pointmaps when uncalibrated)."""
        path = Path(item.path)
        ep = read_dat(path)
        obs = _array(ep[1])
        k, n_cam = obs.shape[:2]
        names = (
            list(ep[3][0].keys())
            if len(ep) > 3 and ep[3] and isinstance(ep[3][0], dict) and len(ep[3][0]) == n_cam
            else [f"cam{i}" for i in range(n_cam)]
        )
        if self.cameras:
            if len(self.cameras) != n_cam:
                raise InputError(path, f"holds {n_cam} cameras; --cameras names {len(self.cameras)}")
            names = list(self.cameras)
        if self._layout is not None and names != [c.name for c in self._layout.cameras]:
            raise InputError(
                path, f"cameras {names} differ from the first episode's {[c.name for c in self._layout.cameras]}"
            )
        gripper_poses = np.stack([_array(p).reshape(8) for p in ep[4]]).astype(np.float64)
        actions = np.stack([_array(p).reshape(8) for p in ep[2]]).astype(np.float32)
        calib = {}
        for name in names:
            cal = self.calibration.cameras.get(name) if self.calibration else None
            calib[name] = (cal.intrinsics(), cal.camera_to_world()) if cal is not None else None
        trajectory = [_array(t).reshape(-1, 8).tolist() for t in ep[5]] if len(ep) > 5 else []
        ctx = _Context(
            path=str(path),
            cameras=names,
            calib=calib,
            ee_pose=gripper_poses[:, None, :7],
            gripper=(gripper_poses[:, None, 7] > 0.5).astype(np.float32),
            gripper_raw=gripper_poses[:, None, 7].astype(np.float32),
            joints=np.zeros((k, 0), np.float32),
            extras={"action": actions},
        )
        meta = EpisodeMeta(
            source_path=str(path),
            task=item.info["task"],
            length=k,
            variation=item.info["variation"],
            keyposes=list(range(1, k)),
            extra={"keyframe_observations": True, "frame_ids": [int(i) for i in ep[0]], "trajectory": trajectory},
        )
        return OpenedEpisode(meta=meta, context=ctx)

    def layout(self, first: OpenedEpisode) -> DatasetLayout:
        """The cameras of the first file; one arm, no joints, the next keypose as extras/action."""
        obs_shape = read_dat(Path(first.context.path))[1][0].shape  # (n_cam, 2, 3, H, W)
        h, w = int(obs_shape[-2]), int(obs_shape[-1])
        self._layout = DatasetLayout(
            cameras=[CameraSpec(name=n, height=h, width=w) for n in first.context.cameras],
            n_arms=1,
            joint_dim=0,
            fps=1.0,
            extras={"action": (8,)},
            keypose_method=KeyposeMethod(
                name="3dda_keyframes",
                params={"frames": "each frame is a keyframe observation; fps 1 stands for one keyframe per step"},
            ),
        )
        return self._layout

    def decode_frames(self, context: _Context, frames: Sequence[int]) -> list[Frame]:
        """RGB from [-1, 1] back to uint8, XYZ to pointmaps ((0, 0, 0) is no depth), cameras fitted or calibrated."""
        path = Path(context.path)
        obs = _array(read_dat(path)[1])
        out = []
        for t in frames:
            cams = {}
            for c, name in enumerate(context.cameras):
                rgb = np.clip(np.round((obs[t, c, 0].transpose(1, 2, 0) + 1.0) / 2.0 * 255.0), 0, 255).astype(np.uint8)
                pm = obs[t, c, 1].transpose(1, 2, 0).astype(np.float32).copy()
                pm[np.all(pm == 0.0, axis=-1)] = np.nan
                K, c2w = context.calib[name] or self._fit(pm, path, name, t)
                cams[name] = CameraFrame(rgb=rgb, intrinsics=K, extrinsics=c2w, pointmap=pm)
            out.append(frame_at(context, t, cams))
        return out

    @staticmethod
    def _fit(pm: np.ndarray, path: Path, cam: str, t: int) -> tuple[np.ndarray, np.ndarray]:
        """The camera of one pointmap, or an InputError asking for a calibration file."""
        try:
            K, c2w, rms = fit_pinhole(pm)
        except ValueError as exc:
            raise InputError(
                path,
                f"camera {cam!r} frame {t}: no camera can be fitted to its points ({exc}); pass --calibration FILE",
            ) from None
        if rms > MAX_FIT_RMS:
            raise InputError(
                path,
                f"camera {cam!r} frame {t}: the fitted camera reprojects with {rms:.2f} px RMS error (not a pinhole point cloud); pass --calibration FILE",
            )
        return K, c2w
