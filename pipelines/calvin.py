"""CALVIN split folders (one npz per frame) into frames of the dataset contract.

Episodes are the language-annotated segments of `lang_annotations/auto_lang_ann.npy` (default)
or the recorded play episodes of `ep_start_end_ids.npy`. Frame files are read lazily, one at a
time: opening an episode reads only its low-dimensional arrays, decoding reads images and depth.
Cameras come from `.hydra/merged_config.yaml` (else CALVIN's recording defaults); the static
camera is a fixed OpenGL look-at, the gripper camera is rebuilt per frame from `robot_obs`; both
are turned into OpenCV camera-to-world extrinsics, so the stored pointmaps equal CALVIN's own
deprojection.
"""

from __future__ import annotations

import io
import os
import re
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from geomola.data.frames import CameraFrame, EpisodeMeta, Frame
from geomola.data.stage_times import stage
from geomola.errors import ConfigError, InputError
from geomola.geometry import (
    euler_xyz_to_matrix,
    euler_xyz_to_quat_xyzw,
    intrinsics_from_fov,
    look_at_view_matrix,
    opencv_c2w_from_opengl_view,
    rpy_matrix,
)
from geomola.pipelines.base import DatasetLayout, EpisodeInput, OpenedEpisode, frame_at
from geomola.pipelines.keyposes import dda_calvin_keyposes, gripper_stop_keyposes
from geomola.pipelines.safe_pickle import RestrictedUnpickler, StandIn
from geomola.schemas.models import CameraSpec, KeyposeMethod

CALVIN_FPS = 30.0
CAMERAS = ("static", "gripper")
SEGMENTS = ("lang", "play")
LOW_DIM = {"actions": (7,), "rel_actions": (7,), "robot_obs": (15,), "scene_obs": (24,)}
LANG_ANN = Path("lang_annotations") / "auto_lang_ann.npy"
KEYPOSE_METHODS = {
    "dda": ("dda_calvin", {"top_fraction": 0.2, "min_gap": 5}),
    "gripper-stop": ("gripper_stop", {"stop_delta": 0.1, "threshold": 0.5, "min_gap": 5}),
}
_FRAME = re.compile(r"episode_(\d+)\.npz$")


@dataclass(frozen=True)
class CalvinCamera:
    """A CALVIN camera as its recording config describes it (static: a fixed look-at)."""

    name: str
    fov: float
    width: int
    height: int
    near: float
    far: float
    look_from: tuple[float, float, float] | None = None
    look_at: tuple[float, float, float] | None = None
    up: tuple[float, float, float] | None = None


DEFAULT_CAMERAS = {
    "static": CalvinCamera(
        "static",
        10.0,
        200,
        200,
        0.01,
        10.0,
        look_from=(2.871459009488717, -2.166602199425597, 2.555159848480571),
        look_at=(-0.026242351159453392, -0.0302329882979393, 0.3920000493526459),
        up=(0.4041403970338857, 0.22629790978217404, 0.8862616969685161),
    ),
    "gripper": CalvinCamera("gripper", 75.0, 84, 84, 0.01, 2.0),
}


def static_view_matrix(cam: CalvinCamera) -> np.ndarray:
    """OpenGL world-to-camera matrix of a static CALVIN camera (its look-at)."""
    return look_at_view_matrix(cam.look_from, cam.look_at, cam.up)


def gripper_camera_link(robot_obs: np.ndarray) -> np.ndarray:
    """World pose (..., 4, 4) of the gripper camera link: T_tcp · Tz(-0.14) · Tx(-0.1) · RPY(1.3, 0, -1.57)."""
    obs = np.asarray(robot_obs, dtype=np.float64)
    tcp = np.zeros(obs.shape[:-1] + (4, 4))
    tcp[..., :3, :3] = euler_xyz_to_matrix(obs[..., 3:6])
    tcp[..., :3, 3] = obs[..., 0:3]
    tcp[..., 3, 3] = 1.0
    mount = np.eye(4)
    mount[:3, :3] = rpy_matrix(1.3, 0.0, -1.57)
    mount[:3, 3] = (-0.1, 0.0, -0.14)  # the two translations commute: both precede the rotation
    return tcp @ mount


def gripper_view_matrix(robot_obs: np.ndarray) -> np.ndarray:
    """OpenGL view matrices (..., 4, 4) of the gripper camera: from the link toward its +y, up = its -z."""
    link = gripper_camera_link(robot_obs)
    eye = link[..., :3, 3]
    return look_at_view_matrix(eye, eye + link[..., :3, 1], -link[..., :3, 2])


def read_camera_config(split_dir: Path) -> dict[str, CalvinCamera]:
    """Cameras from `.hydra/merged_config.yaml` (searched at the split and its parent), else the defaults."""
    for path in (split_dir / ".hydra" / "merged_config.yaml", split_dir.parent / ".hydra" / "merged_config.yaml"):
        if path.is_file():
            return _cameras_from_yaml(path)
    return dict(DEFAULT_CAMERAS)


def _cameras_from_yaml(path: Path) -> dict[str, CalvinCamera]:
    """Parse the `cameras` mapping of a merged config; fields it lacks keep CALVIN's defaults."""
    try:
        cfg = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise InputError(path, f"cannot be parsed as YAML ({exc})") from None
    section = _find_cameras(cfg)
    out = dict(DEFAULT_CAMERAS)
    if section is None:
        return out
    for name, default in DEFAULT_CAMERAS.items():
        spec = section.get(name)
        if not isinstance(spec, dict):
            continue
        try:
            fields = {
                "fov": float(spec.get("fov", default.fov)),
                "width": int(spec.get("width", default.width)),
                "height": int(spec.get("height", default.height)),
                "near": float(spec.get("nearval", default.near)),
                "far": float(spec.get("farval", default.far)),
            }
            for key, attr in (("look_from", "look_from"), ("look_at", "look_at"), ("up_vector", "up")):
                value = spec.get(key, getattr(default, attr))
                fields[attr] = None if value is None else tuple(float(v) for v in value)
                if fields[attr] is not None and len(fields[attr]) != 3:
                    raise ValueError(f"{key} must have 3 values")
        except (TypeError, ValueError) as exc:
            raise InputError(path, f"cameras.{name}: {exc}") from None
        out[name] = replace(default, **fields)
    return out


def _find_cameras(cfg: Any) -> dict | None:
    """The first mapping named `cameras` holding a static or gripper entry, searched depth first."""
    if isinstance(cfg, dict):
        cams = cfg.get("cameras")
        if isinstance(cams, dict) and ("static" in cams or "gripper" in cams):
            return cams
        for value in cfg.values():
            found = _find_cameras(value)
            if found is not None:
                return found
    return None


class _AnnotationUnpickler(RestrictedUnpickler):
    """Numpy arrays and plain containers only; OmegaConf containers become stand-ins made plain later."""

    def find_class(self, module: str, name: str) -> Any:
        if module == "omegaconf" or module.startswith("omegaconf."):
            return type(name, (StandIn,), {"__module__": "geomola.standin.omegaconf"})
        return super().find_class(module, name)


def _plain(value: Any) -> Any:
    """OmegaConf stand-ins to plain lists, dicts and values (recursively)."""
    if isinstance(value, StandIn):
        state = value.__dict__
        if "_content" in state:
            return _plain(state["_content"])
        if "_val" in state:
            return _plain(state["_val"])
        return state
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    return value


def load_pickled_npy(path: Path) -> Any:
    """The object stored in a pickled `.npy` file (CALVIN's dicts), without running arbitrary code."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            _, _, dtype = reader(f)
            if dtype != np.dtype(object):
                f.seek(0)
                return np.load(f, allow_pickle=False)
            array = _AnnotationUnpickler(io.BytesIO(f.read())).load()
    except FileNotFoundError:
        raise InputError(path, "is missing") from None
    except Exception as exc:  # noqa: BLE001 - truncated or foreign pickles raise many types
        raise InputError(path, f"cannot be read as a pickled .npy ({type(exc).__name__}: {exc})") from None
    return _plain(array.item() if isinstance(array, np.ndarray) and array.shape == () else array)


def _load_int_npy(path: Path) -> np.ndarray:
    """A plain integer .npy array (ep_start_end_ids, ep_lens)."""
    try:
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError(path, "is missing") from None
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(path, f"cannot be read as .npy ({exc})") from None
    if not np.issubdtype(arr.dtype, np.integer):
        raise InputError(path, f"holds {arr.dtype}, expected integer frame ids")
    return arr


def is_split_dir(path: Path) -> bool:
    """Whether `path` looks like a CALVIN split folder."""
    return path.is_dir() and (
        (path / "ep_start_end_ids.npy").is_file() or (path / LANG_ANN).is_file() or _first_frame_name(path) is not None
    )


def split_dirs(raw: Path) -> list[Path]:
    """The split folders under `raw`: raw itself, or its training/validation (then any other) splits."""
    if is_split_dir(raw):
        return [raw]
    children = [d for d in sorted(raw.iterdir()) if d.is_dir() and is_split_dir(d)] if raw.is_dir() else []
    order = {"training": 0, "validation": 1}
    return sorted(children, key=lambda d: (order.get(d.name, 2), d.name))


def _first_frame_name(split: Path) -> str | None:
    """Name of some episode_N.npz in `split` (scans until the first match only)."""
    with os.scandir(split) as it:
        for entry in it:
            if _FRAME.fullmatch(entry.name):
                return entry.name
    return None


def frame_digits(split: Path) -> int:
    """Zero padding of the frame file names present (7 in CALVIN, 6 in some tools)."""
    name = _first_frame_name(split)
    if name is None:
        raise InputError(split, "holds no episode_XXXXXXX.npz frame files")
    return len(_FRAME.fullmatch(name).group(1))


def frame_path(split: Path, frame_id: int, digits: int) -> Path:
    """The npz file of frame `frame_id`."""
    return split / f"episode_{frame_id:0{digits}d}.npz"


def _scene_label(ranges: dict | None, start: int) -> str | None:
    """The scene_info.npy scene whose inclusive frame range holds `start` (a label only)."""
    for name, bounds in (ranges or {}).items():
        lo, hi = (int(v) for v in np.asarray(bounds).reshape(-1)[:2])
        if lo <= start <= hi:
            return str(name)
    return None


@dataclass
class _Context:
    """What decode_frames needs for one episode (picklable, low-dim only)."""

    paths: list[str]
    cameras: dict[str, CalvinCamera]
    intrinsics: dict[str, np.ndarray]  # (3, 3)
    extrinsics: dict[str, np.ndarray]  # (T, 4, 4) OpenCV camera-to-world
    image_size: tuple[int, int] | None
    ee_pose: np.ndarray  # (T, 1, 7)
    gripper: np.ndarray  # (T, 1)
    gripper_raw: np.ndarray  # (T, 1)
    joints: np.ndarray  # (T, 7)
    extras: dict[str, np.ndarray]


class CalvinSource:
    """The CALVIN reader of the conversion driver."""

    name = "calvin"

    def __init__(
        self,
        segments: str = "lang",
        tasks: Sequence[str] | None = None,
        cameras: Sequence[str] = CAMERAS,
        keyposes: str = "dda",
        image_size: tuple[int, int] | None = None,
    ):
        if segments not in SEGMENTS:
            raise ConfigError(f"--segments must be one of {list(SEGMENTS)}, not {segments!r}")
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown or not cameras:
            raise ConfigError(f"unknown CALVIN camera(s) {unknown}; choose from {list(CAMERAS)}")
        if keyposes not in KEYPOSE_METHODS:
            raise ConfigError(f"--keyposes must be one of {list(KEYPOSE_METHODS)}, not {keyposes!r}")
        if tasks and segments == "play":
            raise ConfigError(
                "--tasks filters language segments; play episodes have no task (drop --tasks or use --segments lang)"
            )
        self.segments = segments
        self.tasks = tuple(tasks) if tasks else None
        self.cameras = tuple(cameras)
        self.keyposes = keyposes
        self.image_size = image_size
        self._annotations: dict[str, dict] = {}

    def __getstate__(self) -> dict:
        """Pickle without the annotation cache (workers only decode frames)."""
        state = dict(self.__dict__)
        state["_annotations"] = {}
        return state

    def options(self) -> dict[str, Any]:
        """Options recorded in the manifest."""
        return {
            "segments": self.segments,
            "tasks": list(self.tasks) if self.tasks else None,
            "cameras": list(self.cameras),
            "keyposes": self.keyposes,
            "image_size": list(self.image_size) if self.image_size else None,
        }

    # ------------------------------------------------------------------ discover
    def discover(self, raw: Path) -> list[EpisodeInput]:
        """Episodes of a split folder or of every split of a dataset root, in split then frame order."""
        raw = Path(raw)
        splits = split_dirs(raw)
        if not splits:
            raise InputError(
                raw,
                "is not a CALVIN split folder (no ep_start_end_ids.npy, lang_annotations/ or episode_*.npz) nor a dataset root holding training/ and validation/ splits",
            )
        items: list[EpisodeInput] = []
        for split in splits:
            digits = frame_digits(split)
            scenes = self._scene_info(split)
            base = {"split": split.name, "split_dir": str(split), "digits": digits}
            if self.segments == "lang":
                items.extend(self._lang_items(split, base, scenes))
            else:
                items.extend(self._play_items(split, base, scenes))
        if self.tasks:
            self._check_tasks(raw, items)
        return items

    def _scene_info(self, split: Path) -> dict | None:
        """scene_info.npy as {scene: [first, last]}, or None when absent (validation splits)."""
        path = split / "scene_info.npy"
        if not path.is_file():
            return None
        value = load_pickled_npy(path)
        if not isinstance(value, dict):
            raise InputError(path, f"holds {type(value).__name__}, expected a dict of scene frame ranges")
        return value

    def annotations(self, split: Path) -> dict:
        """The split's auto_lang_ann.npy (loaded once per source), checked for the documented keys."""
        key = str(split)
        if key not in self._annotations:
            path = split / LANG_ANN
            if not path.is_file():
                raise InputError(
                    path,
                    "is missing: this split has no language annotations; pass --segments play to convert the recorded play episodes of ep_start_end_ids.npy instead",
                )
            ann = load_pickled_npy(path)
            try:
                lang, indx = ann["language"], list(ann["info"]["indx"])
                texts, tasks, emb = list(lang["ann"]), list(lang["task"]), np.asarray(lang["emb"], dtype=np.float32)
            except (KeyError, TypeError, IndexError) as exc:
                raise InputError(
                    path, f"lacks {exc}: expected {{'language': {{'ann', 'task', 'emb'}}, 'info': {{'indx'}}}}"
                ) from None
            if not len(texts) == len(tasks) == len(indx) == len(emb):
                raise InputError(
                    path,
                    f"has {len(texts)} instructions, {len(tasks)} tasks, {len(indx)} ranges and {len(emb)} embeddings; they must be equal",
                )
            self._annotations[key] = {"ann": texts, "task": tasks, "emb": emb.reshape(len(emb), -1), "indx": indx}
        return self._annotations[key]

    def _lang_items(self, split: Path, base: dict, scenes: dict | None) -> list[EpisodeInput]:
        """One input per annotated segment (filtered by --tasks)."""
        ann = self.annotations(split)
        items = []
        for i, (rng, task, text) in enumerate(zip(ann["indx"], ann["task"], ann["ann"])):
            if self.tasks and task not in self.tasks:
                continue
            start, end = (int(v) for v in rng)
            info = {
                **base,
                "start": start,
                "end": end,
                "segment": i,
                "task": str(task),
                "instruction": str(text),
                "scene": _scene_label(scenes, start),
            }
            items.append(
                EpisodeInput(key=f"{split.name}/lang-{i:06d}-{start}-{end}", path=f"{split}:{start}-{end}", info=info)
            )
        return items

    def _play_items(self, split: Path, base: dict, scenes: dict | None) -> list[EpisodeInput]:
        """One input per recorded play episode of ep_start_end_ids.npy, sorted by start frame."""
        path = split / "ep_start_end_ids.npy"
        ids = np.atleast_2d(_load_int_npy(path))
        if ids.ndim != 2 or ids.shape[1] != 2:
            raise InputError(path, f"has shape {ids.shape}, expected (N, 2) inclusive [start, end] frame ids")
        items = []
        for start, end in sorted((int(a), int(b)) for a, b in ids):
            if end < start:
                raise InputError(path, f"episode [{start}, {end}] ends before it starts")
            info = {
                **base,
                "start": start,
                "end": end,
                "segment": None,
                "task": "play",
                "instruction": None,
                "scene": _scene_label(scenes, start),
            }
            items.append(EpisodeInput(key=f"{split.name}/play-{start}-{end}", path=f"{split}:{start}-{end}", info=info))
        return items

    def _check_tasks(self, raw: Path, items: list[EpisodeInput]) -> None:
        """--tasks names must exist in the annotations."""
        known = sorted({t for split in split_dirs(raw) for t in self.annotations(split)["task"]})
        unknown = [t for t in self.tasks if t not in known]
        if unknown:
            raise ConfigError(f"--tasks {unknown} not found in the annotations of {raw}; tasks present: {known}")

    def input_files(self, item: EpisodeInput) -> list[Path]:
        """The frame npz files of an episode (what a resume checks for changes)."""
        info = item.info
        return [frame_path(Path(info["split_dir"]), i, info["digits"]) for i in range(info["start"], info["end"] + 1)]

    # ------------------------------------------------------------------ open
    def open_episode(self, item: EpisodeInput) -> OpenedEpisode:
        """Read the low-dim arrays of every frame of the episode (checks that all files exist)."""
        info = item.info
        split = Path(info["split_dir"])
        ids = range(info["start"], info["end"] + 1)
        paths = [frame_path(split, i, info["digits"]) for i in ids]
        lows = {k: np.empty((len(paths), *shape)) for k, shape in LOW_DIM.items()}
        for t, path in enumerate(paths):
            for k, v in _read_npz(
                path, tuple(LOW_DIM), f"frame {ids[t]} of episode {info['start']}-{info['end']}"
            ).items():
                if v.shape != LOW_DIM[k]:
                    raise InputError(split, f"{path.name}: {k} has shape {v.shape}, expected {LOW_DIM[k]}")
                lows[k][t] = v
        robot = lows["robot_obs"]
        cams = read_camera_config(split)
        ctx = _Context(
            paths=[str(p) for p in paths],
            cameras={c: cams[c] for c in self.cameras},
            intrinsics={c: intrinsics_from_fov(cams[c].fov, cams[c].height, cams[c].width) for c in self.cameras},
            extrinsics={c: self._extrinsics(cams[c], robot) for c in self.cameras},
            image_size=self.image_size,
            ee_pose=np.concatenate([robot[:, 0:3], euler_xyz_to_quat_xyzw(robot[:, 3:6])], axis=1)[:, None, :],
            gripper=((robot[:, 14:15] + 1.0) / 2.0).clip(0.0, 1.0),
            gripper_raw=robot[:, 14:15].copy(),
            joints=robot[:, 7:14].copy(),
            extras=lows,
        )
        lang = info["segment"] is not None
        with stage("keyposes"):
            keyposes = self._keyposes(ctx)
        meta = EpisodeMeta(
            source_path=item.path,
            task=info["task"],
            length=len(paths),
            instructions=[info["instruction"]] if lang else [],
            keyposes=keyposes,
            lang_embedding=self.annotations(split)["emb"][info["segment"]].copy() if lang else None,
            extra={
                "split": info["split"],
                "scene": info["scene"],
                "frame_start": info["start"],
                "frame_end": info["end"],
                "segment": info["segment"],
                "kind": self.segments,
            },
        )
        return OpenedEpisode(meta=meta, context=ctx)

    @staticmethod
    def _extrinsics(cam: CalvinCamera, robot_obs: np.ndarray) -> np.ndarray:
        """(T, 4, 4) OpenCV camera-to-world: the static look-at repeated, or the gripper camera per frame."""
        if cam.name == "gripper":
            return opencv_c2w_from_opengl_view(gripper_view_matrix(robot_obs))
        return np.broadcast_to(opencv_c2w_from_opengl_view(static_view_matrix(cam)), (len(robot_obs), 4, 4)).copy()

    def _keyposes(self, ctx: _Context) -> list[int]:
        """Keyposes by the selected heuristic on positions, gripper and joint velocities."""
        _, params = KEYPOSE_METHODS[self.keyposes]
        if self.keyposes == "dda":
            return dda_calvin_keyposes(ctx.ee_pose[:, 0, :3], ctx.gripper_raw[:, 0], **params)
        joint_vel = np.diff(ctx.joints, axis=0, prepend=ctx.joints[:1]) * CALVIN_FPS
        return gripper_stop_keyposes(ctx.gripper, joint_vel[:, None, :], **params)

    def layout(self, first: OpenedEpisode) -> DatasetLayout:
        """Cameras at the requested (or configured) size, one arm, 7 joints, CALVIN's extras, 30 fps."""
        ctx: _Context = first.context
        specs = []
        for name, cam in ctx.cameras.items():
            h, w = self.image_size or (cam.height, cam.width)
            specs.append(CameraSpec(name=name, height=h, width=w))
        method, params = KEYPOSE_METHODS[self.keyposes]
        return DatasetLayout(
            cameras=specs,
            n_arms=1,
            joint_dim=7,
            fps=CALVIN_FPS,
            extras=dict(LOW_DIM),
            keypose_method=KeyposeMethod(name=method, params=params),
        )

    # ------------------------------------------------------------------ decode
    def decode_frames(self, context: _Context, frames: Sequence[int]) -> list[Frame]:
        """Read RGB and depth of `frames`, deproject to world pointmaps with each frame's camera."""
        out = []
        for t in frames:
            path = Path(context.paths[t])
            keys = tuple(f"{kind}_{c}" for c in context.cameras for kind in ("rgb", "depth"))
            with stage("read"):
                data = _read_npz(path, keys, f"frame {t} of the episode")
            cams = {}
            for name, cam in context.cameras.items():
                rgb, depth = data[f"rgb_{name}"], data[f"depth_{name}"]
                if rgb.shape != (cam.height, cam.width, 3) or rgb.dtype != np.uint8:
                    raise InputError(
                        path.parent,
                        f"{path.name}: rgb_{name} is {rgb.dtype} {rgb.shape}, expected uint8 {(cam.height, cam.width, 3)} (camera config)",
                    )
                if depth.shape != (cam.height, cam.width):
                    raise InputError(
                        path.parent,
                        f"{path.name}: depth_{name} has shape {depth.shape}, expected {(cam.height, cam.width)} (camera config)",
                    )
                K, c2w = context.intrinsics[name], context.extrinsics[name][t]
                # Depth at (or beyond) the far plane means the ray hit nothing.
                metres = np.where(depth < cam.far * (1 - 1e-6), depth, np.nan).astype(np.float32)
                cams[name] = CameraFrame(rgb=rgb, intrinsics=K, extrinsics=c2w, depth=metres, size=context.image_size)
            out.append(frame_at(context, t, cams))
        return out


def _read_npz(path: Path, keys: tuple[str, ...], what: str) -> dict[str, np.ndarray]:
    """Arrays `keys` of one frame npz; InputError when the file is missing, unreadable or lacks a key.

    Errors name the split folder as the path and begin with the file name, so a skipped
    episode's recorded reason (the problem only) still names the frame file.
    """
    split, name = path.parent, path.name
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise InputError(split, f"{name} lacks {missing} (has {sorted(z.files)})")
            return {k: z[k] for k in keys}
    except FileNotFoundError:
        raise InputError(split, f"{name} is missing ({what})") from None
    except (
        OSError,
        ValueError,
        EOFError,
        zipfile.BadZipFile,
        KeyError,
        zlib.error,
    ) as exc:  # zlib: a corrupt deflate stream
        raise InputError(split, f"{name} cannot be read as a CALVIN frame npz ({type(exc).__name__}: {exc})") from None
