"""LeRobotDataset folders (v2.1 and v3.0) into frames of the dataset contract.

A GeoMoLa export (info.json has a `geomola` key) comes back exactly: pointmaps, per-frame
cameras, end-effector states, raw grippers, extras and episode records are its own features.
Any other LeRobot dataset: RGB from its video or image features `observation.images.CAM`; depth
from `observation.depth.CAM` or `observation.images.CAM_depth` (a parquet array, or a depth
video), back-projected with a calibration file (`geomola.schemas.calibration`, as for ALOHA)
since LeRobot stores no camera model; `--rgb-only` keeps cameras without depth as RGB only.
Such datasets hold joints (`observation.state`) and actions but no end-effector poses unless
`--ee-key` names a feature of n_arms x [x, y, z, qx, qy, qz, qw, gripper]; what a dataset lacks
is recorded in the manifest's conversion options and each episode's `extra["lacks"]`.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geomola.data import lerobot_format as lf
from geomola.data.arrow_columns import arrow, read_columns
from geomola.data.frames import CameraFrame, EpisodeMeta, Frame
from geomola.data.video import VideoBlocks
from geomola.errors import ConfigError, InputError
from geomola.geometry import quat_normalize
from geomola.pipelines.base import DatasetLayout, EpisodeInput, OpenedEpisode, frame_at
from geomola.pipelines.keyposes import gripper_change_keyposes
from geomola.schemas.calibration import AlohaCalibration, load_calibration
from geomola.schemas.models import CameraSpec, KeyposeMethod

DEPTH_KEYS = ("observation.depth.{cam}", "observation.images.{cam}_depth")
IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


@dataclass
class _Camera:
    """Where one camera's data lies: RGB (video or image column), depth, or stored pointmaps and cameras."""

    rgb_key: str
    rgb_kind: str  # "video" | "image"
    size: tuple[int, int]
    depth_key: str | None = None
    depth_kind: str | None = None  # "video" | "array"
    depth_scale: float = 1.0
    pointmap_key: str | None = None  # a GeoMoLa export's own pointmaps
    camera_keys: tuple[str, str] | None = None  # per-frame intrinsics / extrinsics features
    K: np.ndarray | None = None
    c2w: np.ndarray | None = None


@dataclass
class _Context:
    """What decode_frames needs for one episode (picklable)."""

    root: str
    data_path: str
    episode_index: int
    row_start: int  # the `index` of the episode's first frame
    length: int
    fps: float
    cameras: dict[str, _Camera]
    videos: dict[str, tuple[str, int]]  # video feature -> (mp4 path, first frame of the episode in it)
    ee_pose: np.ndarray
    gripper: np.ndarray
    gripper_raw: np.ndarray
    joints: np.ndarray
    extras: dict[str, np.ndarray] = field(default_factory=dict)


_VIDEO = VideoBlocks()  # per process: the decode tasks of an episode share its decoded blocks


class LeRobotSource:
    """The LeRobot reader of the conversion driver."""

    name = "lerobot"

    def __init__(
        self,
        calibration: str | Path | AlohaCalibration | None = None,
        rgb_only: bool = False,
        cameras: Sequence[str] | None = None,
        depth_scale: float | None = None,
        ee_key: str | None = None,
    ):
        if depth_scale is not None and depth_scale <= 0:
            raise ConfigError(f"--depth-scale must be positive metres per depth unit, got {depth_scale}")
        self.calibration_path = (
            None if calibration is None or isinstance(calibration, AlohaCalibration) else Path(calibration)
        )
        self.calibration = calibration if isinstance(calibration, AlohaCalibration) else None
        self.rgb_only = rgb_only
        self.cameras = tuple(cameras) if cameras else None
        self.depth_scale = depth_scale
        self.ee_key = ee_key
        self.info: dict = {}
        self.root: Path | None = None
        self.lacks: list[str] = []
        self._cams: dict[str, _Camera] = {}
        self._tasks: dict[int, str] = {}

    def options(self) -> dict[str, Any]:
        """Options recorded in the manifest, with what the dataset lacks."""
        return {
            "calibration": str(self.calibration_path) if self.calibration_path else None,
            "calibration_data": self.calibration.model_dump(mode="json", exclude_none=True)
            if self.calibration
            else None,
            "rgb_only": self.rgb_only,
            "cameras": list(self.cameras) if self.cameras else None,
            "depth_scale": self.depth_scale,
            "ee_key": self.ee_key,
            "lerobot_version": self.info.get("codebase_version"),
            "lacks": self.lacks,
        }

    @property
    def is_geomola(self) -> bool:
        """Whether the dataset is a GeoMoLa export (everything of the contract is in it)."""
        return isinstance(self.info.get("geomola"), dict)

    @property
    def v3(self) -> bool:
        return str(self.info["codebase_version"]).startswith("v3.")

    # ------------------------------------------------------------------ discover
    def discover(self, raw: Path) -> list[EpisodeInput]:
        """One input per episode of the dataset at RAW, in episode order; plans the cameras."""
        self.root = Path(raw)
        self.info = lf.read_info(self.root)
        if self.calibration is None and self.calibration_path is not None:
            self.calibration = load_calibration(self.calibration_path)
        self._tasks = self._read_tasks()
        self._cams = self._plan_cameras()
        rows = self._episode_rows()
        return [
            EpisodeInput(key=f"episode_{int(r['episode_index']):06d}", path=str(self._data_file(r)), info={"row": r})
            for r in rows
        ]

    def _read_tasks(self) -> dict[int, str]:
        """task_index -> task text (v3 tasks.parquet, v2 tasks.jsonl)."""
        if self.v3:
            path = self.root / lf.TASKS_PATH
            if not path.is_file():
                raise InputError(self.root, f"lacks {lf.TASKS_PATH}")
            table = arrow()[1].read_table(path).to_pydict()
            text = table.get("task") or table.get("__index_level_0__")
            if text is None or "task_index" not in table:
                raise InputError(path, "needs the columns task (or the index) and task_index")
            return {int(i): str(t) for i, t in zip(table["task_index"], text)}
        return {int(r["task_index"]): str(r["task"]) for r in _jsonl(self.root / lf.LEGACY_TASKS)}

    def _episode_rows(self) -> list[dict]:
        """One dict per episode: index, length, tasks, and (v3) where its frames and videos lie."""
        if not self.v3:
            rows = _jsonl(self.root / lf.LEGACY_EPISODES)
        else:
            files = sorted((self.root / lf.EPISODES_DIR).glob("*/*.parquet"))
            if not files:
                raise InputError(self.root, f"holds no episode table under {lf.EPISODES_DIR}/")
            rows = []
            for f in files:
                cols = [c for c in arrow()[1].read_schema(f).names if not c.startswith("stats/")]
                t = read_columns(f, cols)
                rows.extend(dict(zip(t, vals)) for vals in zip(*t.values()))
        for r in rows:
            for key in ("episode_index", "length"):
                if key not in r:
                    raise InputError(self.root, f"an episode entry lacks {key!r}: {sorted(r)}")
        return sorted(rows, key=lambda r: int(r["episode_index"]))

    def _data_file(self, row: dict) -> Path:
        """The parquet file holding an episode's frames."""
        ep = int(row["episode_index"])
        if self.v3:
            return self.root / self.info["data_path"].format(
                chunk_index=int(row["data/chunk_index"]), file_index=int(row["data/file_index"])
            )
        chunk = ep // int(self.info.get("chunks_size", lf.CHUNKS_SIZE))
        return self.root / self.info["data_path"].format(episode_chunk=chunk, episode_index=ep)

    def _video_file(self, row: dict, key: str) -> tuple[Path, float]:
        """The mp4 of a video feature holding an episode, and the episode's start time in it."""
        ep = int(row["episode_index"])
        template = self.info.get("video_path")
        if not template:
            raise InputError(self.root / lf.INFO_PATH, f"feature {key!r} is a video but info.json has no video_path")
        if self.v3:
            path = template.format(
                video_key=key,
                chunk_index=int(row[f"videos/{key}/chunk_index"]),
                file_index=int(row[f"videos/{key}/file_index"]),
            )
            return self.root / path, float(row[f"videos/{key}/from_timestamp"])
        chunk = ep // int(self.info.get("chunks_size", lf.CHUNKS_SIZE))
        return self.root / template.format(episode_chunk=chunk, video_key=key, episode_index=ep), 0.0

    def _plan_cameras(self) -> dict[str, _Camera]:
        """Which features give each camera's RGB, depth or pointmaps, and its camera model."""
        feats = self.info["features"]
        rgb = {
            k[len(lf.IMAGES) :]: k
            for k, f in feats.items()
            if k.startswith(lf.IMAGES)
            and f.get("dtype") in ("video", "image")
            and not (f.get("info") or {}).get("video.is_depth_map")
            and not k.endswith("_depth")
        }
        if self.cameras:
            missing = [c for c in self.cameras if c not in rgb]
            if missing:
                raise InputError(self.root / lf.INFO_PATH, f"has no camera {missing}; cameras: {sorted(rgb)}")
            rgb = {c: rgb[c] for c in self.cameras}
        if not rgb:
            raise InputError(self.root / lf.INFO_PATH, f"has no image or video feature {lf.IMAGES}CAM")
        cams = {}
        for name, key in rgb.items():
            shape = feats[key]["shape"]
            cam = _Camera(rgb_key=key, rgb_kind=feats[key]["dtype"], size=(int(shape[0]), int(shape[1])))
            if self.is_geomola:
                if lf.POINTMAP + name in feats:
                    cam.pointmap_key = lf.POINTMAP + name
                cam.camera_keys = (lf.INTRINSICS + name, lf.EXTRINSICS + name)
            else:
                self._plan_depth(name, cam, feats)
            cams[name] = cam
        return cams

    def _plan_depth(self, name: str, cam: _Camera, feats: dict) -> None:
        """A generic dataset's depth of camera `name` and its calibration (or RGB only)."""
        key = next((k.format(cam=name) for k in DEPTH_KEYS if k.format(cam=name) in feats), None)
        calib = self.calibration.cameras.get(name) if self.calibration else None
        if calib is not None:
            if (calib.height, calib.width) != cam.size:
                raise InputError(
                    self.calibration_path,
                    f"camera {name!r} is calibrated at {calib.width}x{calib.height} but the dataset records {cam.size[1]}x{cam.size[0]}",
                )
            cam.K, cam.c2w = calib.intrinsics(), calib.camera_to_world()
        if key is None or self.rgb_only:
            if key is None and not self.rgb_only:
                raise InputError(
                    self.root / lf.INFO_PATH,
                    f"camera {name!r} has no depth (looked for {', '.join(k.format(cam=name) for k in DEPTH_KEYS)}); pass --rgb-only to keep it as RGB only",
                )
            self._lack(f"depth of camera {name!r} (RGB only: no pointmaps)")
            if calib is None:
                self._lack(f"camera model of {name!r} (intrinsics and extrinsics stored as NaN)")
                cam.K, cam.c2w = np.full((3, 3), np.nan), np.full((4, 4), np.nan)
            return
        if calib is None:
            where = self.calibration_path or "a calibration file"
            raise InputError(
                self.root,
                f"camera {name!r} has depth ({key}) but {where} gives no camera model for it: pass --calibration FILE "
                "(per camera fx, fy, cx, cy, width, height, c2w; schema: geomola/schemas/calibration.schema.json), or --rgb-only",
            )
        f = feats[key]
        cam.depth_key = key
        cam.depth_kind = "video" if f.get("dtype") == "video" else "array"
        integer = cam.depth_kind == "video" or not str(f.get("dtype", "float32")).startswith("float")
        scale = self.depth_scale or calib.depth_scale or (0.001 if integer else 1.0)
        cam.depth_scale = float(scale)

    def _lack(self, what: str) -> None:
        if what not in self.lacks:
            self.lacks.append(what)

    # ------------------------------------------------------------------ open
    def open_episode(self, item: EpisodeInput) -> OpenedEpisode:
        """Read an episode's low-dimensional columns and its record."""
        row = item.info["row"]
        path = Path(item.path)
        ep = int(row["episode_index"])
        feats = self.info["features"]
        low = [
            k
            for k, f in feats.items()
            if f.get("dtype") not in ("video", "image")
            and not k.startswith((lf.POINTMAP, "observation.depth."))
            and not k.endswith("_depth")
        ]
        cols = read_columns(path, low, ep)
        n = len(cols.get("frame_index", cols.get("index", [])))
        if n != int(row["length"]):
            raise InputError(path, f"holds {n} frames of episode {ep}, its episode entry says {row['length']}")
        arrays = {k: np.asarray(v) for k, v in cols.items()}
        fps = float(self.info["fps"])
        tasks = list(row.get("tasks") or [])
        if not tasks and "task_index" in arrays:
            tasks = [self._tasks.get(int(arrays["task_index"][0]), "")]
        if self.is_geomola:
            meta, low_dim = self._geomola_episode(arrays, row, path, n)
        else:
            meta, low_dim = self._generic_episode(arrays, tasks, path, n)
        videos = {}
        for cam in self._cams.values():
            for key, kind in ((cam.rgb_key, cam.rgb_kind), (cam.depth_key, cam.depth_kind)):
                if kind == "video":
                    vpath, t0 = self._video_file(row, key)
                    videos[key] = (str(vpath), round(t0 * fps))
        ctx = _Context(
            root=str(self.root),
            data_path=str(path),
            episode_index=ep,
            row_start=int(arrays["index"][0]) if "index" in arrays else 0,
            length=n,
            fps=fps,
            cameras=self._cams,
            videos=videos,
            **low_dim,
        )
        return OpenedEpisode(meta=meta, context=ctx)

    def _geomola_episode(self, a: dict[str, np.ndarray], row: dict, path: Path, n: int) -> tuple[EpisodeMeta, dict]:
        """Everything of a GeoMoLa export's episode, exactly."""
        m = self.info["geomola"]["manifest"]
        n_arms = int(m["n_arms"])
        state = np.asarray(a[lf.STATE], np.float32).reshape(n, n_arms, 8)
        rec = json.loads(row.get(lf.RECORD_COLUMN) or "{}")
        lang = row.get(lf.LANG_COLUMN)
        low = {
            "ee_pose": state[..., :7],
            "gripper": state[..., 7],
            "gripper_raw": np.asarray(a[lf.GRIPPER_RAW], np.float32).reshape(n, n_arms),
            "joints": np.asarray(a[lf.JOINTS], np.float32).reshape(n, -1)
            if lf.JOINTS in a
            else np.zeros((n, 0), np.float32),
            "extras": {
                e: np.asarray(a[lf.EXTRAS + e], np.float32).reshape(n, *shape)
                for e, shape in m.get("extras", {}).items()
            },
        }
        extra = dict(rec.get("extra") or {})
        extra["lerobot"] = {"episode_index": int(row["episode_index"]), "exported_from": rec.get("source_path")}
        meta = EpisodeMeta(
            source_path=f"{path}#episode_{int(row['episode_index'])}",
            task=rec.get("task", ""),
            length=n,
            instructions=list(rec.get("instructions") or []),
            variation=rec.get("variation"),
            keyposes=[int(k) for k in rec.get("keyposes") or []],
            lang_embedding=None if lang is None else np.asarray(lang, np.float32),
            extra=extra,
        )
        return meta, low

    def _generic_episode(
        self, a: dict[str, np.ndarray], tasks: list[str], path: Path, n: int
    ) -> tuple[EpisodeMeta, dict]:
        """A LeRobot episode of another origin: joints, actions, and end-effector poses where --ee-key gives them."""
        joints = (
            np.asarray(a["observation.state"], np.float32).reshape(n, -1)
            if "observation.state" in a
            else np.zeros((n, 0), np.float32)
        )
        if "observation.state" not in a:
            self._lack("joints (no observation.state)")
        if self.ee_key:
            if self.ee_key not in a:
                raise InputError(path, f"has no feature {self.ee_key!r} (asked for with --ee-key)")
            ee = np.asarray(a[self.ee_key], np.float64).reshape(n, -1)
            if ee.shape[1] % 8:
                raise InputError(
                    path,
                    f"{self.ee_key} has {ee.shape[1]} values per frame, expected n_arms x 8 = x, y, z, qx, qy, qz, qw, gripper",
                )
            ee = ee.reshape(n, -1, 8)
            pose = np.concatenate([ee[..., :3], quat_normalize(ee[..., 3:7])], axis=-1)
            raw = ee[..., 7].astype(np.float32)
            gripper = (raw > 0.5).astype(np.float32)
            keyposes = sorted(set(gripper_change_keyposes(gripper).tolist()) | {n - 1})
        else:
            self._lack("end-effector poses (ee_pose stored as the identity at the origin, gripper 0: pass --ee-key)")
            pose = np.tile(IDENTITY_POSE, (n, 1, 1))
            raw = gripper = np.zeros((n, 1), np.float32)
            keyposes = [n - 1]
        extras = {}
        if "action" in a and np.asarray(a["action"]).ndim == 2:
            extras["action"] = np.asarray(a["action"], np.float32)
        task = tasks[0] if tasks else ""
        meta = EpisodeMeta(
            source_path=f"{path}#episode_{int(a['episode_index'][0]) if 'episode_index' in a else 0}",
            task=task,
            length=n,
            instructions=[t for t in tasks if t],
            keyposes=keyposes,
            extra={"lacks": list(self.lacks)},
        )
        return meta, {"ee_pose": pose, "gripper": gripper, "gripper_raw": raw, "joints": joints, "extras": extras}

    def layout(self, first: OpenedEpisode) -> DatasetLayout:
        """Cameras as recorded, arms and joints from the first episode, the dataset's fps."""
        ctx: _Context = first.context
        specs = [
            CameraSpec(
                name=n,
                height=c.size[0],
                width=c.size[1],
                has_depth=c.pointmap_key is not None or c.depth_key is not None,
            )
            for n, c in ctx.cameras.items()
        ]
        if self.is_geomola:
            method = KeyposeMethod.model_validate(self.info["geomola"]["manifest"]["keypose_method"])
        elif self.ee_key:
            method = KeyposeMethod(name="gripper_change_and_last", params={"threshold": 0.5})
        else:
            method = KeyposeMethod(name="last_frame", params={"why": "no end-effector poses"})
        return DatasetLayout(
            cameras=specs,
            n_arms=ctx.ee_pose.shape[1],
            joint_dim=ctx.joints.shape[1],
            fps=ctx.fps,
            extras={k: tuple(v.shape[1:]) for k, v in ctx.extras.items()},
            keypose_method=method,
        )

    # ------------------------------------------------------------------ decode
    def decode_frames(self, context: _Context, frames: Sequence[int]) -> list[Frame]:
        """RGB from the videos or images, pointmaps stored or back-projected from depth, cameras per frame."""
        lo, hi = min(frames), max(frames) + 1
        keys = []
        for c in context.cameras.values():
            keys += [k for k in (c.pointmap_key, *(c.camera_keys or ())) if k]
            keys += [
                k
                for k, kind in ((c.rgb_key, c.rgb_kind), (c.depth_key, c.depth_kind))
                if k and kind in ("image", "array")
            ]
        cols = (
            read_columns(
                Path(context.data_path), keys, context.episode_index, (context.row_start + lo, context.row_start + hi)
            )
            if keys
            else {}
        )
        video = {
            k: _VIDEO.frames(Path(p), first, context.length, lo, hi, context.fps, self._video_size(context, k))
            for k, (p, first) in context.videos.items()
        }
        out = []
        for t in frames:
            i = t - lo
            cams = {}
            for name, c in context.cameras.items():
                rgb = (
                    video[c.rgb_key][i]
                    if c.rgb_kind == "video"
                    else _decode_image(cols[c.rgb_key][i], context.data_path)
                )
                if c.camera_keys:
                    K, c2w = (
                        np.asarray(cols[c.camera_keys[0]][i], np.float64),
                        np.asarray(cols[c.camera_keys[1]][i], np.float64),
                    )
                else:
                    K, c2w = c.K, c.c2w
                pm = metres = None
                if c.pointmap_key:
                    pm = np.asarray(cols[c.pointmap_key][i], np.float32)
                elif c.depth_key:
                    d = video[c.depth_key][i][..., 0] if c.depth_kind == "video" else np.asarray(cols[c.depth_key][i])
                    metres = (np.asarray(d, np.float64).reshape(c.size) * c.depth_scale).astype(np.float32)
                cams[name] = CameraFrame(
                    rgb=np.asarray(rgb, np.uint8), intrinsics=K, extrinsics=c2w, pointmap=pm, depth=metres
                )
            out.append(frame_at(context, t, cams))
        return out

    @staticmethod
    def _video_size(context: _Context, key: str) -> tuple[int, int]:
        return next(c.size for c in context.cameras.values() if key in (c.rgb_key, c.depth_key))


def _decode_image(value: Any, where: str) -> np.ndarray:
    """An image feature's cell ({bytes, path} as `datasets` stores it) as RGB uint8."""
    data = value.get("bytes") if isinstance(value, dict) else value
    img = cv2.imdecode(np.frombuffer(data or b"", np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise InputError(where, "an image cell cannot be decoded (no PNG/JPEG bytes)")
    return img[..., ::-1]


def _jsonl(path: Path) -> list[dict]:
    """The records of a JSON-lines file, with an error naming the file and line."""
    if not path.is_file():
        raise InputError(path.parent.parent, f"lacks {path.parent.name}/{path.name}")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise InputError(path, f"line {n} is not JSON ({exc})") from None
    return out
