"""RLBench demos (PerAct's `all_variations` layout or upstream's `variationN`) into frames.

The low-dimensional `low_dim_obs.pkl` is read with the restricted unpickler; images are PNGs
named by frame index; depth is RLBench's 24-bit PNG encoding between near and far. Cameras are
converted from RLBench's negative-focal convention to OpenCV with camera-to-world extrinsics.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geomola.data.frames import CameraFrame, EpisodeMeta, Frame
from geomola.data.stage_times import stage
from geomola.errors import InputError
from geomola.geometry import rlbench_depth_bgr_to_metres, rlbench_to_opencv
from geomola.pipelines.base import DatasetLayout, EpisodeInput, OpenedEpisode, frame_at
from geomola.pipelines.images import png_size, read_image
from geomola.pipelines.keyposes import peract_keyposes
from geomola.pipelines.safe_pickle import load_restricted
from geomola.schemas.models import CameraSpec, KeyposeMethod

CAMERAS = ("front", "left_shoulder", "right_shoulder", "overhead", "wrist")
RLBENCH_FPS = 20.0  # RLBench records at the simulator's 20 Hz control rate (dt = 0.05 s)
_NUM = re.compile(r"(\d+)$")
KEYPOSE_PARAMS = {"stop_delta": 0.1, "stop_buffer": 4}


def _number(name: str) -> int:
    """Trailing integer of a folder name (episode12 -> 12), -1 if none."""
    m = _NUM.search(name)
    return int(m.group(1)) if m else -1


def _variation_dirs(task_dir: Path) -> list[Path]:
    """Variation folders of a task: `all_variations` (PerAct) or `variationN` (upstream)."""
    dirs = [
        d
        for d in task_dir.iterdir()
        if d.is_dir() and (d.name == "all_variations" or re.fullmatch(r"variation\d+", d.name))
    ]
    return sorted(dirs, key=lambda d: (d.name != "all_variations", _number(d.name)))


@dataclass
class _Context:
    """Everything decode_frames needs for one episode (picklable)."""

    episode_dir: str
    cameras: tuple[str, ...]
    image_size: tuple[int, int] | None
    intrinsics: dict[str, np.ndarray]  # (T, 3, 3) OpenCV
    extrinsics: dict[str, np.ndarray]  # (T, 4, 4) OpenCV camera-to-world
    near: dict[str, np.ndarray]
    far: dict[str, np.ndarray]
    ee_pose: np.ndarray
    gripper: np.ndarray
    joints: np.ndarray
    gripper_raw: np.ndarray  # RLBench's gripper_open is already 1 open / 0 closed
    extras: dict[str, np.ndarray]


class RLBenchSource:
    """The RLBench reader of the conversion driver."""

    name = "rlbench"

    def __init__(self, cameras: Sequence[str] = ("front",), image_size: tuple[int, int] | None = None):
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown or not cameras:
            raise InputError(None, f"unknown RLBench camera(s) {unknown}; choose from {list(CAMERAS)}")
        self.cameras = tuple(cameras)
        self.image_size = image_size

    def options(self) -> dict[str, Any]:
        """Options recorded in the manifest."""
        return {"cameras": list(self.cameras), "image_size": list(self.image_size) if self.image_size else None}

    def discover(self, raw: Path) -> list[EpisodeInput]:
        """Episodes of one task folder or of a folder of task folders."""
        raw = Path(raw)
        tasks = [raw] if _variation_dirs(raw) else sorted(d for d in raw.iterdir() if d.is_dir() and _variation_dirs(d))
        if not tasks:
            raise InputError(
                raw,
                "no RLBench task found: expected TASK/all_variations/episodes/episodeK or TASK/variationN/episodes/episodeK",
            )
        items = []
        for task in tasks:
            for var in _variation_dirs(task):
                ep_root = var / "episodes"
                episodes = (
                    sorted(
                        (d for d in ep_root.iterdir() if d.is_dir() and d.name.startswith("episode")),
                        key=lambda d: _number(d.name),
                    )
                    if ep_root.is_dir()
                    else []
                )
                for ep in episodes:
                    items.append(
                        EpisodeInput(
                            key=f"{task.name}/{var.name}/{ep.name}",
                            path=str(ep),
                            info={"task": task.name, "variation_dir": var.name},
                        )
                    )
        return items

    def input_files(self, item: EpisodeInput) -> list[Path]:
        """The files a conversion of the episode reads (what a resume checks for changes): its pickles
        and the PNGs of the converted cameras; the other cameras' and the masks' (10x more) are not read."""
        ep_dir = Path(item.path)
        names = ("low_dim_obs.pkl", "variation_descriptions.pkl", "variation_number.pkl")
        files = [ep_dir / n for n in names] + [ep_dir.parent.parent / "variation_descriptions.pkl"]
        for cam in self.cameras:
            for kind in ("rgb", "depth"):
                folder = ep_dir / f"{cam}_{kind}"
                try:
                    pngs = sorted(e.name for e in os.scandir(folder) if e.name.endswith(".png"))
                except OSError:  # missing: open_episode names it
                    pngs = []
                files.extend(folder / n for n in pngs)
        return files

    def open_episode(self, item: EpisodeInput) -> OpenedEpisode:
        """Read the demo pickle and descriptions, and check that every PNG is there."""
        ep_dir = Path(item.path)
        demo = load_restricted(ep_dir / "low_dim_obs.pkl")
        observations = getattr(demo, "_observations", None)
        if not isinstance(observations, list) or not observations:
            raise InputError(
                ep_dir / "low_dim_obs.pkl", "holds no observations (expected an rlbench.demo.Demo with _observations)"
            )
        n = len(observations)
        instructions = self._instructions(ep_dir)
        variation = self._variation(ep_dir, item, demo)
        for cam in self.cameras:
            for kind in ("rgb", "depth"):
                folder = ep_dir / f"{cam}_{kind}"
                if not folder.is_dir():
                    raise InputError(folder, f"is missing (camera {cam!r} was asked for)")
                pngs = {e.name for e in os.scandir(folder) if e.name.endswith(".png")}
                if len(pngs) < n:
                    raise InputError(folder, f"has {len(pngs)} PNGs but low_dim_obs.pkl has {n} observations")
                missing = [t for t in range(n) if f"{t}.png" not in pngs]
                if missing:
                    raise InputError(folder / f"{missing[0]}.png", "is missing")
        ctx = self._context(ep_dir, observations)
        gripper = ctx.gripper[:, 0]
        velocities = np.stack([_field(o, "joint_velocities", ep_dir, i, (7,)) for i, o in enumerate(observations)])
        with stage("keyposes"):
            keyposes = peract_keyposes(gripper, velocities, **KEYPOSE_PARAMS)
        meta = EpisodeMeta(
            source_path=str(ep_dir),
            task=item.info["task"],
            length=n,
            instructions=instructions,
            variation=variation,
            keyposes=keyposes,
        )
        return OpenedEpisode(meta=meta, context=ctx)

    def _instructions(self, ep_dir: Path) -> list[str]:
        """The paraphrases in variation_descriptions.pkl (the episode's own, else its variation's)."""
        for path in (ep_dir / "variation_descriptions.pkl", ep_dir.parent.parent / "variation_descriptions.pkl"):
            if path.is_file():
                value = load_restricted(path)
                if not isinstance(value, (list, tuple)) or not all(isinstance(s, str) for s in value):
                    raise InputError(path, "is not a list of strings")
                return list(value)
        raise InputError(ep_dir / "variation_descriptions.pkl", "is missing (also looked one level up)")

    def _variation(self, ep_dir: Path, item: EpisodeInput, demo: Any) -> int:
        """Variation number: PerAct's variation_number.pkl, else the variationN folder, else the Demo's."""
        path = ep_dir / "variation_number.pkl"
        if path.is_file():
            value = load_restricted(path)
            if not isinstance(value, (int, np.integer)):
                raise InputError(path, f"holds {type(value).__name__}, expected an int")
            return int(value)
        if item.info["variation_dir"].startswith("variation"):
            return _number(item.info["variation_dir"])
        return int(getattr(demo, "variation_number", 0))

    def _context(self, ep_dir: Path, observations: list) -> _Context:
        """Low-dim arrays and per-frame cameras in the dataset contract."""
        pkl = ep_dir / "low_dim_obs.pkl"
        intr, extr, near, far = {}, {}, {}, {}
        for cam in self.cameras:
            Ks, Es, ns, fs = [], [], [], []
            for i, obs in enumerate(observations):
                misc = getattr(obs, "misc", None) or {}
                keys = [f"{cam}_camera_{k}" for k in ("intrinsics", "extrinsics", "near", "far")]
                if any(k not in misc for k in keys):
                    raise InputError(
                        pkl,
                        f"observation {i} has no calibration for camera {cam!r} (misc lacks {[k for k in keys if k not in misc]})",
                    )
                Ks.append(np.asarray(misc[keys[0]], np.float64))
                Es.append(np.asarray(misc[keys[1]], np.float64))
                ns.append(float(misc[keys[2]]))
                fs.append(float(misc[keys[3]]))
            try:
                K, E = rlbench_to_opencv(np.stack(Ks), np.stack(Es))
            except ValueError as exc:
                raise InputError(pkl, f"camera {cam!r}: {exc}") from None
            intr[cam], extr[cam], near[cam], far[cam] = K, E, np.array(ns), np.array(fs)
        pose = np.stack([_field(o, "gripper_pose", pkl, i, (7,)) for i, o in enumerate(observations)])
        gripper = np.array([[float(_field(o, "gripper_open", pkl, i, ()))] for i, o in enumerate(observations)])
        joints = np.stack([_field(o, "joint_positions", pkl, i, (7,)) for i, o in enumerate(observations)])
        extras = {
            "joint_velocities": np.stack(
                [_field(o, "joint_velocities", pkl, i, (7,)) for i, o in enumerate(observations)]
            ),
            "gripper_joint_positions": np.stack(
                [_field(o, "gripper_joint_positions", pkl, i, (2,)) for i, o in enumerate(observations)]
            ),
        }
        if getattr(observations[0], "ignore_collisions", None) is not None:
            extras["ignore_collisions"] = np.stack(
                [_field(o, "ignore_collisions", pkl, i, ()).reshape(1) for i, o in enumerate(observations)]
            )
        return _Context(
            episode_dir=str(ep_dir),
            cameras=self.cameras,
            image_size=self.image_size,
            intrinsics=intr,
            extrinsics=extr,
            near=near,
            far=far,
            ee_pose=pose[:, None, :],
            gripper=gripper,
            joints=joints,
            gripper_raw=gripper,
            extras=extras,
        )

    def layout(self, first: OpenedEpisode) -> DatasetLayout:
        """Cameras at the requested (or native) size, one arm, 7 joints."""
        ctx: _Context = first.context
        specs = []
        for cam in self.cameras:
            if self.image_size:
                h, w = self.image_size
            else:
                h, w = read_image(Path(ctx.episode_dir) / f"{cam}_rgb" / "0.png").shape[:2]
            specs.append(CameraSpec(name=cam, height=h, width=w))
        return DatasetLayout(
            cameras=specs,
            n_arms=1,
            joint_dim=7,
            fps=RLBENCH_FPS,
            extras={k: v.shape[1:] for k, v in ctx.extras.items()},
            keypose_method=KeyposeMethod(name="peract", params=KEYPOSE_PARAMS),
        )

    def decode_frames(self, context: _Context, frames: Sequence[int]) -> list[Frame]:
        """Decode RGB and depth PNGs of `frames` into RGB, pointmaps and cameras."""
        ep = Path(context.episode_dir)
        out = []
        for t in frames:
            cams = {}
            for cam in context.cameras:
                rgb_png, depth_png = f"{ep}/{cam}_rgb/{t}.png", f"{ep}/{cam}_depth/{t}.png"  # str: no Path per file
                rgb, depth_bgr = read_image(rgb_png), read_image(depth_png, bgr=True)
                with stage("decode"):
                    if depth_bgr.shape[:2] != rgb.shape[:2]:
                        raise _size_mismatch(ep, cam, t, rgb.shape[:2], depth_bgr.shape[:2])
                    # A pixel at the far plane saw nothing: it has no valid point (NaN).
                    metres = rlbench_depth_bgr_to_metres(depth_bgr, context.near[cam][t], context.far[cam][t])
                cams[cam] = CameraFrame(
                    rgb=rgb,
                    intrinsics=context.intrinsics[cam][t],
                    extrinsics=context.extrinsics[cam][t],
                    depth=metres,
                    size=context.image_size,
                )
            out.append(frame_at(context, t, cams))
        return out


def _field(obs: Any, name: str, path: Path, index: int, shape: tuple[int, ...]) -> np.ndarray:
    """An observation field as float64 with the expected shape, or an InputError."""
    value = getattr(obs, name, None)
    if value is None:
        raise InputError(path, f"observation {index} has no {name}")
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise InputError(path, f"observation {index}: {name} has shape {arr.shape}, expected {shape}")
    return arr


def _size_mismatch(ep: Path, cam: str, t: int, rgb_hw: tuple[int, ...], depth_hw: tuple[int, ...]) -> InputError:
    """The error for frame t's RGB and depth PNGs of different sizes, blaming the one that differs
    from another frame of the episode (both when neither matches it)."""
    rgb_png, depth_png = ep / f"{cam}_rgb" / f"{t}.png", ep / f"{cam}_depth" / f"{t}.png"
    sizes = f"RGB {rgb_hw[1]}x{rgb_hw[0]}, depth {depth_hw[1]}x{depth_hw[0]}"
    for ref in (0, 1):
        if ref == t:
            continue
        try:
            ref_rgb, ref_depth = (png_size(ep / f"{cam}_{kind}" / f"{ref}.png") for kind in ("rgb", "depth"))
        except InputError:
            continue
        if ref_rgb != ref_depth:
            continue
        hw = f"{ref_rgb[1]}x{ref_rgb[0]}"
        if tuple(depth_hw) == ref_rgb:
            return InputError(
                rgb_png, f"is {rgb_hw[1]}x{rgb_hw[0]} but the episode's frames (and this frame's depth) are {hw}"
            )
        if tuple(rgb_hw) == ref_rgb:
            return InputError(
                depth_png, f"is {depth_hw[1]}x{depth_hw[0]} but the episode's frames (and this frame's RGB) are {hw}"
            )
        return InputError(ep, f"frame {t} of camera {cam!r}: {sizes}, the episode's frames are {hw}")
    return InputError(ep, f"frame {t} of camera {cam!r}: the RGB and depth PNGs differ in size ({sizes})")
