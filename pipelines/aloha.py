"""ALOHA HDF5 episodes (ACT / mobile-aloha / gym-aloha recordings) into frames of the dataset contract.

Images are plain (T, H, W, 3) RGB or, in the compressed layout, (T, L) JPEG buffers written by
`cv2.imencode` from RGB arrays, so `cv2.imdecode` returns them as recorded (no channel swap).
Depth comes from `/observations/images/CAM_depth` or `/observations/images_depth/CAM`; intrinsics
and camera-to-world extrinsics from a calibration file (`geomola.schemas.calibration`).

End-effector poses, (T, 2, 7) = arm (0 left, 1 right) x [x, y, z, qx, qy, qz, qw] in the
calibration's world frame, are read from `/observations/ee_pose` when a recorder stored it
((T, 14) is accepted and reshaped), else computed by forward kinematics of the ViperX 300s
(`aloha_fk`, gym-aloha's MuJoCo model) and mapped by the calibration's `model_to_world`.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import h5py
import numpy as np

from geomola.data.frames import CameraFrame, EpisodeMeta, Frame
from geomola.data.stage_times import stage
from geomola.errors import ConfigError, InputError
from geomola.geometry import matrix_to_quat_xyzw, quat_normalize, quat_xyzw_to_matrix
from geomola.pipelines.base import DatasetLayout, EpisodeInput, OpenedEpisode, frame_at
from geomola.pipelines.keyposes import gripper_stop_keyposes
from geomola.schemas.calibration import AlohaCalibration, load_calibration, missing_calibration_message
from geomola.schemas.models import CameraSpec, KeyposeMethod

GRIPPER_OPEN_COMMAND = 0.5  # normalised gripper command above which the gripper counts as open

ALOHA_FPS = 50.0
GRIPPER_INDEX = (6, 13)
ARM_JOINTS = (slice(0, 6), slice(7, 13))
KEYPOSE_PARAMS = {"stop_delta": 0.1, "threshold": 0.5, "min_gap": 5}
EE_SOURCES = ("auto", "file", "fk")
_NUM = re.compile(r"(\d+)")


def depth_paths(cam: str) -> tuple[str, str]:
    """The two depth layouts looked for: act-plus-plus style and AgileX style."""
    return f"/observations/images/{cam}_depth", f"/observations/images_depth/{cam}"


def _natural(path: Path) -> tuple:
    """Sort key: episode_2 before episode_10."""
    return tuple(int(p) if p.isdigit() else p for p in _NUM.split(str(path)))


def decode_jpeg_rgb(buffer: np.ndarray, where: str) -> np.ndarray:
    """A (zero-padded) JPEG buffer written by cv2.imencode from RGB, back to that RGB array."""
    img = cv2.imdecode(np.ascontiguousarray(buffer, dtype=np.uint8), cv2.IMREAD_COLOR) if buffer.size else None
    if img is None:
        raise InputError(where, "cannot be decoded as a JPEG buffer (truncated or not an image)")
    return img  # cv2.imencode saw RGB as if it were BGR: decoding gives the same channel order back


@dataclass
class _Camera:
    """How to read one camera of one episode."""

    rgb: str
    compressed: bool
    depth: str | None
    depth_compressed: bool
    depth_scale: float
    K: np.ndarray
    c2w: np.ndarray


@dataclass
class _Context:
    """What decode_frames needs for one episode (picklable)."""

    path: str
    cameras: dict[str, _Camera]
    image_size: tuple[int, int] | None
    ee_pose: np.ndarray  # (T, 2, 7)
    gripper: np.ndarray  # (T, 2)
    gripper_raw: np.ndarray  # (T, 2)
    joints: np.ndarray  # (T, 14)
    extras: dict[str, np.ndarray]
    fps: float
    shapes: dict[str, tuple[int, int]]  # camera -> recorded (H, W)


class AlohaSource:
    """The ALOHA reader of the conversion driver."""

    name = "aloha"

    def __init__(
        self,
        calibration: str | Path | AlohaCalibration | None = None,
        cameras: Sequence[str] | None = None,
        rgb_only: bool = False,
        depth_scale: float | None = None,
        fps: float | None = None,
        instruction: str | None = None,
        instructions_file: str | Path | None = None,
        image_size: tuple[int, int] | None = None,
        ee_pose: str = "auto",
    ):
        if ee_pose not in EE_SOURCES:
            raise ConfigError(f"--ee-pose must be one of {list(EE_SOURCES)}, not {ee_pose!r}")
        if depth_scale is not None and depth_scale <= 0:
            raise ConfigError(f"--depth-scale must be positive metres per depth unit, got {depth_scale}")
        if fps is not None and fps <= 0:
            raise ConfigError(f"--fps must be positive, got {fps}")
        self.calibration_path = (
            None if calibration is None or isinstance(calibration, AlohaCalibration) else Path(calibration)
        )
        self.calibration = calibration if isinstance(calibration, AlohaCalibration) else None
        self.cameras = tuple(cameras) if cameras else None
        self.rgb_only = rgb_only
        self.depth_scale = depth_scale
        self.fps = fps
        self.instruction = instruction
        self.instructions_file = None if instructions_file is None else Path(instructions_file)
        self.instruction_map: dict[str, list[str]] = {}
        self.image_size = image_size
        self.ee_pose = ee_pose
        self._layout: DatasetLayout | None = None

    def options(self) -> dict[str, Any]:
        """Options recorded in the manifest (the calibration's content too, so a changed file never resumes)."""
        return {
            "calibration": str(self.calibration_path) if self.calibration_path else None,
            "calibration_data": self.calibration.model_dump(mode="json", exclude_none=True)
            if self.calibration
            else None,
            "cameras": list(self.cameras) if self.cameras else None,
            "rgb_only": self.rgb_only,
            "depth_scale": self.depth_scale,
            "fps": self.fps,
            "instruction": self.instruction,
            "instructions_file": str(self.instructions_file) if self.instructions_file else None,
            "image_size": list(self.image_size) if self.image_size else None,
            "ee_pose": self.ee_pose,
        }

    # ------------------------------------------------------------------ discover
    def discover(self, raw: Path) -> list[EpisodeInput]:
        """Every *.hdf5 under RAW (or RAW itself), naturally sorted; loads calibration and instructions.

        Without --instruction / --instructions, RAW/instructions.json is used when present.
        """
        raw = Path(raw)
        self._load_calibration(raw)
        default_map = (raw if raw.is_dir() else raw.parent) / "instructions.json"
        if self.instructions_file is None and self.instruction is None and default_map.is_file():
            self.instructions_file = default_map  # what the sim recorder writes beside its episodes
        if self.instructions_file is not None:
            self.instruction_map = _load_instruction_map(self.instructions_file)
        files = (
            [raw]
            if raw.is_file()
            else sorted((p for p in raw.rglob("*.hdf5") if p.is_file()), key=lambda p: _natural(p.relative_to(raw)))
        )
        root = raw.parent if raw.is_file() else raw
        items = []
        for f in files:
            rel = f.relative_to(root).as_posix()
            task = f.parent.name if f.parent != root or raw.is_file() else root.name
            items.append(EpisodeInput(key=rel, path=str(f), info={"task": task, "rel": rel}))
        return items

    def _load_calibration(self, raw: Path) -> None:
        """The calibration: given, --calibration FILE, or RAW/calibration.json; else an error saying how to write one."""
        if self.calibration is not None:
            return
        if self.calibration_path is None:
            default = (raw if raw.is_dir() else raw.parent) / "calibration.json"
            if not default.is_file():
                raise InputError(raw, missing_calibration_message(raw if raw.is_dir() else raw.parent))
            self.calibration_path = default
        self.calibration = load_calibration(self.calibration_path)

    def _instructions(self, item: EpisodeInput) -> list[str]:
        """The episode's instruction(s): the map's entry (by relative path or file name), else --instruction."""
        rel = item.info["rel"]
        for key in (rel, Path(rel).name, Path(rel).stem):
            if key in self.instruction_map:
                return self.instruction_map[key]
        return [self.instruction] if self.instruction else []

    # ------------------------------------------------------------------ open
    def open_episode(self, item: EpisodeInput) -> OpenedEpisode:
        """Read joints, velocities, actions and poses; check every camera's datasets and lengths."""
        path = Path(item.path)
        try:
            f = h5py.File(path, "r")
        except OSError as exc:
            raise InputError(path, f"cannot be opened as HDF5 (truncated or not an HDF5 file: {exc})") from None
        with f:
            qpos = _low_dim(f, path, "/observations/qpos")
            T = len(qpos)
            arrays = {"qvel": _low_dim(f, path, "/observations/qvel"), "action": _low_dim(f, path, "/action")}
            for name, arr in arrays.items():
                if len(arr) != T:
                    raise InputError(
                        path,
                        f"mismatched lengths: /{'observations/' if name == 'qvel' else ''}{name} has {len(arr)} frames but /observations/qpos has {T}",
                    )
            cams, shapes = self._cameras(f, path, T)
            fps = self._fps(f, path)
            ee, ee_from = self._ee_pose(f, path, qpos)
            sim = bool(f.attrs["sim"]) if "sim" in f.attrs else None
        # The state is the commanded gripper (/action: the leader arm or the scripted command), open
        # when above half: the measured opening (kept raw) reads ~0.6 both half-open and when
        # closed on an object, which a policy cannot tell apart (seen in closed-loop rollouts).
        grip_raw = qpos[:, list(GRIPPER_INDEX)]
        gripper = (arrays["action"][:, list(GRIPPER_INDEX)] > GRIPPER_OPEN_COMMAND).astype(np.float32)
        arm_vel = np.stack([arrays["qvel"][:, s] for s in ARM_JOINTS], axis=1)
        with stage("keyposes"):
            keyposes = gripper_stop_keyposes(gripper, arm_vel, **KEYPOSE_PARAMS)
        ctx = _Context(
            path=str(path),
            cameras=cams,
            image_size=self.image_size,
            ee_pose=ee,
            gripper=gripper,
            gripper_raw=grip_raw,
            joints=qpos,
            extras=arrays,
            fps=fps,
            shapes=shapes,
        )
        meta = EpisodeMeta(
            source_path=str(path),
            task=item.info["task"],
            length=T,
            instructions=self._instructions(item),
            keyposes=keyposes,
            extra={
                "file": item.info["rel"],
                "fps": fps,
                "compressed": any(c.compressed for c in cams.values()),
                "sim": sim,
                "ee_pose_from": ee_from,
            },
        )
        return OpenedEpisode(meta=meta, context=ctx)

    def _cameras(self, f: h5py.File, path: Path, T: int) -> tuple[dict[str, _Camera], dict[str, tuple[int, int]]]:
        """The cameras to convert, with their datasets checked against the calibration and qpos length."""
        images = f.get("/observations/images")
        if not isinstance(images, h5py.Group):
            raise InputError(path, "lacks the group /observations/images")
        present = sorted(k for k in images if not k.endswith("_depth") and isinstance(images[k], h5py.Dataset))
        calib = self.calibration
        if self.cameras:
            missing = [c for c in self.cameras if c not in present]
            if missing:
                raise InputError(path, f"has no camera {missing} under /observations/images (cameras: {present})")
            names = list(self.cameras)
            for c in names:
                calib.camera(c, self.calibration_path)
        else:
            names = [c for c in present if c in calib.cameras]
            if not names:
                raise InputError(
                    self.calibration_path,
                    f"calibrates none of the cameras in {path} ({present}); calibrated: {sorted(calib.cameras)}",
                )
        cams, shapes = {}, {}
        for name in names:
            ds = images[name]
            where = f"/observations/images/{name}"
            compressed = ds.ndim == 2
            if not compressed and (ds.ndim != 4 or ds.shape[-1] != 3 or ds.dtype != np.uint8):
                raise InputError(
                    path,
                    f"{where} is {ds.dtype} {ds.shape}: expected (T, H, W, 3) uint8 RGB or (T, L) uint8 JPEG buffers",
                )
            if len(ds) != T:
                raise InputError(
                    path, f"mismatched lengths: {where} has {len(ds)} frames but /observations/qpos has {T}"
                )
            hw = (
                decode_jpeg_rgb(_read(ds, 0, path, where), f"{path}:{where}[0]").shape[:2]
                if compressed
                else tuple(ds.shape[1:3])
            )
            cal = calib.camera(name, self.calibration_path)
            if (cal.height, cal.width) != hw:
                raise InputError(
                    self.calibration_path,
                    f"camera {name!r} is calibrated at {cal.width}x{cal.height} but {path} records {hw[1]}x{hw[0]}",
                )
            depth, depth_compressed, scale = self._depth(f, path, name, T, hw, cal.depth_scale)
            cams[name] = _Camera(
                rgb=where,
                compressed=compressed,
                depth=depth,
                depth_compressed=depth_compressed,
                depth_scale=scale,
                K=cal.intrinsics(),
                c2w=cal.camera_to_world(),
            )
            shapes[name] = hw
        self._check_layout(path, cams, shapes)
        return cams, shapes

    def _depth(
        self, f: h5py.File, path: Path, cam: str, T: int, hw: tuple[int, int], calib_scale: float | None
    ) -> tuple[str | None, bool, float]:
        """The camera's depth dataset, whether it is encoded per frame, and metres per unit."""
        found = next((p for p in depth_paths(cam) if isinstance(f.get(p), h5py.Dataset)), None)
        if found is None:
            if self.rgb_only:
                return None, False, 1.0
            raise InputError(
                path,
                f"camera {cam!r} has no depth: looked for {' and '.join(depth_paths(cam))}; pass --rgb-only to keep it as RGB only",
            )
        ds = f[found]
        if len(ds) != T:
            raise InputError(path, f"mismatched lengths: {found} has {len(ds)} frames but /observations/qpos has {T}")
        encoded = ds.ndim == 2
        if encoded:
            first = cv2.imdecode(np.ascontiguousarray(_read(ds, 0, path, found), np.uint8), cv2.IMREAD_UNCHANGED)
            if first is None or first.ndim != 2:
                raise InputError(path, f"{found}[0] cannot be decoded as a single-channel depth image")
            dshape, dtype = first.shape, first.dtype
        else:
            dshape, dtype = tuple(ds.shape[1:]), ds.dtype
        if tuple(dshape) != tuple(hw):
            raise InputError(path, f"{found} frames are {dshape} but the RGB frames are {tuple(hw)}")
        if self.depth_scale is not None:
            scale = self.depth_scale
        elif calib_scale is not None:
            scale = calib_scale
        else:
            scale = 1.0 if np.issubdtype(dtype, np.floating) else 0.001  # integer depth: millimetres
        return found, encoded, float(scale)

    def _check_layout(self, path: Path, cams: dict[str, _Camera], shapes: dict[str, tuple[int, int]]) -> None:
        """Later episodes must have the first episode's cameras and depth availability."""
        if self._layout is None:
            return
        want = {c.name: c.has_depth for c in self._layout.cameras}
        have = {n: c.depth is not None for n, c in cams.items()}
        if want != have:
            raise InputError(path, f"cameras (name: has depth) {have} differ from the first episode's {want}")

    def _fps(self, f: h5py.File, path: Path) -> float:
        """--fps, else the file's `fps` (or 1/`dt`) attribute, else ALOHA's 50 Hz."""
        if self.fps is not None:
            fps = float(self.fps)
        elif "fps" in f.attrs:
            fps = float(f.attrs["fps"])
        elif "dt" in f.attrs:
            fps = 1.0 / float(f.attrs["dt"])
        else:
            fps = ALOHA_FPS
        if self._layout is not None and abs(fps - self._layout.fps) > 1e-6:
            raise InputError(
                path, f"records at {fps} fps but the first episode at {self._layout.fps} fps (convert them separately)"
            )
        return fps

    def _ee_pose(self, f: h5py.File, path: Path, qpos: np.ndarray) -> tuple[np.ndarray, str]:
        """(T, 2, 7) poses in the calibration's world and where they came from: the file's, else FK."""
        T = len(qpos)
        if self.ee_pose != "fk" and "/observations/ee_pose" in f:
            arr = np.asarray(_read(f["/observations/ee_pose"], slice(None), path, "/observations/ee_pose"), np.float64)
            if arr.shape in ((T, 14), (T, 2, 7)):
                arr = arr.reshape(T, 2, 7)
                arr[..., 3:] = quat_normalize(arr[..., 3:])
                return arr, "file"
            raise InputError(
                path,
                f"/observations/ee_pose has shape {arr.shape}, expected ({T}, 2, 7): arm x [x, y, z, qx, qy, qz, qw]",
            )
        if self.ee_pose == "file":
            raise InputError(path, "lacks /observations/ee_pose (asked for with --ee-pose file)")
        from geomola.pipelines.aloha_fk import forward_kinematics

        with stage("poses"):
            return _transform_poses(forward_kinematics(qpos), self.calibration.model_to_world_matrix()), "fk"

    def layout(self, first: OpenedEpisode) -> DatasetLayout:
        """Cameras (RGB-D or RGB only), two arms, 14 joints, action and qvel extras, the recording's fps."""
        ctx: _Context = first.context
        specs = []
        for name, cam in ctx.cameras.items():
            h, w = self.image_size or ctx.shapes[name]
            specs.append(CameraSpec(name=name, height=h, width=w, has_depth=cam.depth is not None))
        self._layout = DatasetLayout(
            cameras=specs,
            n_arms=2,
            joint_dim=14,
            fps=ctx.fps,
            extras={"action": (14,), "qvel": (14,)},
            keypose_method=KeyposeMethod(
                name="gripper_stop_union",
                params={**KEYPOSE_PARAMS, "arms": 2, "velocities": "qvel of the 6 arm joints (rad/s)"},
            ),
        )
        return self._layout

    # ------------------------------------------------------------------ decode
    def decode_frames(self, context: _Context, frames: Sequence[int]) -> list[Frame]:
        """Decode RGB (JPEG or plain) and depth of `frames` into RGB, world pointmaps and cameras."""
        path = Path(context.path)
        out = []
        try:
            with stage("read"):
                f = h5py.File(path, "r")
        except OSError as exc:
            raise InputError(path, f"cannot be opened as HDF5 (truncated or not an HDF5 file: {exc})") from None
        with f:
            with stage("read"):  # each dataset's frames in one read: h5py costs ~0.1 ms per call
                data = {
                    key: _read_frames(f[key], frames, path, key)
                    for cam in context.cameras.values()
                    for key in (cam.rgb, cam.depth)
                    if key is not None
                }
        for i, t in enumerate(frames):
            cams = {}
            for name, cam in context.cameras.items():
                raw = data[cam.rgb][i]
                with stage("decode"):
                    rgb = decode_jpeg_rgb(raw, f"{path}:{cam.rgb}[{t}]") if cam.compressed else np.asarray(raw)
                if rgb.shape[:2] != context.shapes[name]:
                    raise InputError(
                        path, f"{cam.rgb}[{t}] is {rgb.shape[:2]}, the episode's frames are {context.shapes[name]}"
                    )
                metres = None
                if cam.depth is not None:
                    with stage("decode"):
                        metres = _depth_metres(data[cam.depth][i], cam, path, t)  # 0 (no surface) and NaN: no point
                    if metres.shape != rgb.shape[:2]:
                        raise InputError(path, f"{cam.depth}[{t}] is {metres.shape}, the RGB frame {rgb.shape[:2]}")
                cams[name] = CameraFrame(
                    rgb=rgb, intrinsics=cam.K, extrinsics=cam.c2w, depth=metres, size=context.image_size
                )
            out.append(frame_at(context, t, cams))
        return out


def _depth_metres(d: np.ndarray, cam: _Camera, path: Path, t: int) -> np.ndarray:
    """One frame's depth in metres (float depth at scale 1 as it is: the float64 round trip changes nothing)."""
    if cam.depth_compressed:
        d = cv2.imdecode(np.ascontiguousarray(d, np.uint8), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise InputError(path, f"{cam.depth}[{t}] cannot be decoded")
    if cam.depth_scale == 1.0 and np.issubdtype(d.dtype, np.floating):
        return d
    return np.asarray(d, dtype=np.float64) * cam.depth_scale


def _read_frames(ds: h5py.Dataset, frames: Sequence[int], path: Path, where: str) -> Sequence[np.ndarray]:
    """ds's rows `frames`: one sliced read when they are consecutive (the driver's chunks), else one per frame."""
    lo = frames[0] if len(frames) else 0
    if list(frames) == list(range(lo, lo + len(frames))):
        return _read(ds, slice(lo, lo + len(frames)), path, where)
    return [_read(ds, t, path, where) for t in frames]


def _read(ds: h5py.Dataset, index: Any, path: Path, where: str) -> np.ndarray:
    """ds[index]; a truncated or corrupt dataset becomes an InputError naming file and dataset."""
    try:
        return ds[index]
    except (OSError, ValueError, RuntimeError) as exc:
        raise InputError(path, f"cannot read {where} (truncated or corrupt: {exc})") from None


def _low_dim(f: h5py.File, path: Path, where: str) -> np.ndarray:
    """A (T, 14) float dataset as float64, or an InputError naming what is missing or wrong."""
    if where not in f or not isinstance(f[where], h5py.Dataset):
        raise InputError(path, f"lacks the dataset {where}")
    arr = np.asarray(_read(f[where], slice(None), path, where), dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 14 or len(arr) == 0:
        raise InputError(path, f"{where} has shape {arr.shape}, expected (T, 14) in ALOHA's two-arm layout")
    return arr


def _transform_poses(poses: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (..., 7) xyz + quaternion xyzw poses."""
    if np.allclose(T, np.eye(4)):
        return poses
    out = poses.copy()
    out[..., :3] = poses[..., :3] @ T[:3, :3].T + T[:3, 3]
    out[..., 3:] = matrix_to_quat_xyzw(T[:3, :3] @ quat_xyzw_to_matrix(poses[..., 3:]))
    return out


def _load_instruction_map(path: Path) -> dict[str, list[str]]:
    """{episode file (relative path, name or stem): instruction or [paraphrases]} from a JSON file."""
    try:
        raw = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(path, "instructions file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(path, f"is not readable JSON ({exc})") from None
    if not isinstance(raw, dict):
        raise InputError(path, 'must be a JSON object {"episode_0.hdf5": "instruction", ...}')
    out = {}
    for key, value in raw.items():
        if isinstance(value, str):
            out[str(key)] = [value]
        elif isinstance(value, list) and all(isinstance(v, str) for v in value):
            out[str(key)] = list(value)
        else:
            raise InputError(path, f"entry {key!r} must be a string or a list of strings")
    return out
