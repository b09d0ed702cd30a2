"""Frame windows for motion-latent pretraining: w past and w future frames of every frame t.

The past is o^{t-(w-1)s}, ..., o^t (s = stride). The future is either the next w frames at the
same stride (`future="stride"`: o^{t+s}, ..., o^{t+ws}) or w frames spread evenly up to the
episode's next keypose, the pose the policy predicts (`future="keypose"`, see `keypose_future`).

`FrameWindowDataset` is a map-style dataset over a global index of (episode, t), one entry per
frame of the chosen episodes. Windows that run over an episode's start or end repeat the edge
frame and mark it in `pad_past` / `pad_future` (True = a real frame, False = a repeated edge).

Cameras: pass one name (`cameras="front"`) for arrays without a camera axis, (w, 3, H, W); pass a
list (`cameras=["static", "gripper"]`, or None for all the dataset's cameras) for a camera axis,
(w, n_cams, 3, H, W), so a model can take one or two views. Cameras of different stored sizes
need `image_size` (all are resized to it).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset
from torch.utils.data import default_collate

from geomola.data.union import scene_bounds_of
from geomola.errors import ConfigError
from geomola.geometry.backproject import RayCache


def normalize_points(points: np.ndarray, lo: Sequence[float], hi: Sequence[float], clip: bool = True) -> np.ndarray:
    """World-frame XYZ (..., 3) to [-1, 1] per axis by the box [lo, hi] (clipped unless `clip=False`); NaN stays NaN."""
    lo_a, hi_a = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
    span = np.maximum(hi_a - lo_a, 1e-6)
    out = 2.0 * (points - lo_a) / span - 1.0
    return np.clip(out, -1.0, 1.0) if clip else out


def denormalize_points(x: np.ndarray | torch.Tensor, lo: Sequence[float], hi: Sequence[float]) -> Any:
    """Inverse of `normalize_points` (without the clipping): [-1, 1] (..., 3) back to metres."""
    lo_a, hi_a = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
    span = np.maximum(hi_a - lo_a, 1e-6)
    if isinstance(x, torch.Tensor):
        lo_t, span_t = torch.as_tensor(lo_a, device=x.device), torch.as_tensor(span, device=x.device)
        return (x + 1.0) * 0.5 * span_t + lo_t
    return (x + 1.0) * 0.5 * span + lo_a


FUTURES = ("stride", "keypose")


def check_future(future: str) -> None:
    """ConfigError unless `future` names a way to pick the future frames (`FUTURES`)."""
    if future not in FUTURES:
        raise ConfigError(f"future must be one of {FUTURES}, got {future!r}")


def next_keypose(t: int, length: int, keyposes: Sequence[int]) -> int:
    """The first keypose after frame t, or the episode's last frame when t is at or after the last keypose."""
    later = [int(k) for k in keyposes if t < int(k) < length]
    return min(later) if later else length - 1


def keypose_future(t: int, length: int, window: int, keyposes: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Future frame indices of anchor t spread evenly over (t, k] (k = `next_keypose`) and their real-frame masks.

    future_i = t + ceil(i (k - t) / w), i = 1..w, so the last is k; a gap shorter than w repeats
    frames (real ones, mask True). At the episode's last frame there is no future: w repeats, mask False.
    """
    gap = next_keypose(t, length, keyposes) - t
    if gap <= 0:
        return np.full(window, length - 1), np.zeros(window, bool)
    steps = -(-gap * np.arange(1, window + 1) // window)
    return t + steps, np.ones(window, bool)


def window_frames(
    t: int,
    length: int,
    window: int,
    stride: int = 1,
    future: str = "stride",
    keyposes: Sequence[int] = (),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Past and future frame indices of anchor t (edge-clamped) and their real-frame masks.

    past = t-(w-1)s, ..., t-s, t (s = stride); future="stride": t+s, ..., t+ws; future="keypose":
    w frames spread over (t, next keypose] (`keypose_future`). Masks are False where clamped.
    """
    check_future(future)
    past = t + stride * np.arange(-(window - 1), 1)
    real_past = past >= 0
    if future == "keypose":
        fut, real_future = keypose_future(t, length, window, keyposes)
    else:
        fut = t + stride * np.arange(1, window + 1)
        real_future = fut < length
    return np.clip(past, 0, length - 1), np.clip(fut, 0, length - 1), real_past, real_future


def _resize(frames: np.ndarray, size: tuple[int, int], nearest: bool) -> np.ndarray:
    """Resize (F, H, W, C) images to size (H', W'): area/linear for RGB, nearest for pointmaps."""
    if frames.shape[1:3] == size:
        return frames
    shrink = size[0] < frames.shape[1]
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return np.stack([cv2.resize(f, (size[1], size[0]), interpolation=interp) for f in frames])


def encoder_rgb(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The motion encoder's RGB input: uint8 (F, H, W, 3) frames of one camera -> float32 (F, 3, H', W') in [-1, 1]."""
    img = _resize(frames, size, nearest=False)
    return img.astype(np.float32).transpose(0, 3, 1, 2) / 127.5 - 1.0


def encoder_points(frames: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The pixels the model keeps of metric (F, H, W, 3) pointmaps (NaN invalid): float32 (F, H', W', 3),
    nearest resize to `size` (no point is blended with its neighbours)."""
    return _resize(frames.astype(np.float32), size, nearest=True)


def encoder_pointmap(
    frames: np.ndarray, size: tuple[int, int], lo: Sequence[float], hi: Sequence[float]
) -> tuple[np.ndarray, np.ndarray]:
    """The motion encoder's pointmap input: metric (F, H, W, 3) pointmaps of one camera (NaN invalid) ->
    float32 (F, 3, H', W') normalised to [-1, 1] by the box [lo, hi], 0 where invalid, and valid (F, 1, H', W')."""
    pm = encoder_points(frames, size)
    valid = np.isfinite(pm).all(-1)
    pm = np.where(valid[..., None], normalize_points(pm, lo, hi), 0.0).astype(np.float32)
    return pm.transpose(0, 3, 1, 2), valid[:, None]


def encoder_rays(
    intrinsics: np.ndarray,
    extrinsics: np.ndarray,
    points: np.ndarray,
    stored_size: tuple[int, int],
    cache: RayCache,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What rebuilds the kept pixels' points (`encoder_points` of frames stored at `stored_size` (H, W))
    from a distance along their rays: float32 unit world directions (F, 3, H', W'), camera centres
    (F, 3, 1, 1) and each kept point's distance from its centre (F, 1, H', W'; unclipped by the scene
    box; 0 where invalid), from the frames' intrinsics (F, 3, 3), camera-to-world extrinsics (F, 4, 4)
    and the kept metric points (F, H', W', 3, NaN invalid)."""
    size = tuple(points.shape[1:3])
    rays = []
    for K, c2w in zip(intrinsics, extrinsics):
        full = cache.rays(K, c2w, *stored_size)  # (H, W, 3), unit camera-z component
        kept = _resize(full[None], size, nearest=True)[0]
        rays.append(kept / np.linalg.norm(kept, axis=-1, keepdims=True))
    origin = np.asarray(extrinsics, np.float32)[:, :3, 3]
    ranges = np.nan_to_num(np.linalg.norm(points - origin[:, None, None], axis=-1), nan=0.0)
    return (
        np.stack(rays).transpose(0, 3, 1, 2).astype(np.float32),
        origin[:, :, None, None],
        ranges[:, None].astype(np.float32),
    )


# item key of windows whose pixel arrays all hold the current frame (`FrameWindowDataset.item(current_only=True)`)
CURRENT_ONLY = "current_frame_only"


class FrameWindowDataset(TorchDataset):
    """Past/future RGB and pointmap windows for every frame of `episodes` of a converted dataset.

    Item keys (w = window; shapes for a single camera, a list of cameras adds a camera axis after w):
      rgb_past, rgb_future            float32 (w, 3, H, W) in [-1, 1]
      pointmap_past, pointmap_future  float32 (w, 3, H, W), XYZ normalised to [-1, 1] by `bounds`
                                      (lo, hi; default the dataset's scene box), clipped, 0 where invalid
      valid_past, valid_future        bool (w, 1, H, W): the pixel has a valid point
      pad_past, pad_future            bool (w,): True for a real frame, False for an edge repeat
      ee_state_past, ee_state_future  float32 (w, n_arms, 8): xyz, quaternion xyzw, gripper
      rays_past, rays_future          with `rays=True` (`encoder_rays`, for `model.pointmap_input`
                                      "range"): float32 (w, 3, H, W) unit world directions of the
                                      kept pixels' rays,
      origin_past, origin_future      float32 (w, 3, 1, 1) the camera centres, and
      range_past, range_future        float32 (w, 1, H, W) each point's distance from its centre
                                      (not clipped by the box; 0 where invalid)
      instruction (str, paraphrase index % n), task (str), episode (int), frame (int: t),
      lang_embedding                  float32 (D,), or (0,) when the dataset stores none
      current_frame_only              True, only in the items of `item(index, current_only=True)`
    `rgb=False` / `pointmap=False` skip those arrays (the ablations that switch a branch off);
    `current_only=True` makes every item an `item(index, current_only=True)` (what the VAEs train on).
    """

    def __init__(
        self,
        ds: Any,
        episodes: Sequence[int] | None = None,
        window: int = 1,
        cameras: str | Sequence[str] | None = None,
        image_size: int | tuple[int, int] | None = None,
        stride: int = 1,
        rgb: bool = True,
        pointmap: bool = True,
        future: str = "stride",
        bounds: tuple[Sequence[float], Sequence[float]] | None = None,
        rays: bool = False,
        current_only: bool = False,
    ):
        if window < 1 or stride < 1:
            raise ConfigError(f"window ({window}) and stride ({stride}) must be >= 1")
        check_future(future)
        if rays and not pointmap:
            raise ConfigError("rays rebuild pointmaps: FrameWindowDataset(rays=True) needs pointmap=True")
        self.ds, self.window, self.stride, self.future = ds, int(window), int(stride), future
        self.with_rgb, self.with_pointmap, self.with_rays = rgb, pointmap, rays
        self.current_only = current_only
        self._ray_cache = RayCache(max_entries=16)
        self.episodes = list(range(len(ds))) if episodes is None else [int(e) for e in episodes]
        bad = [e for e in self.episodes if not 0 <= e < len(ds)]
        if bad or not self.episodes:
            raise ConfigError(f"{ds.path}: episode indices {bad or '(none)'} not in 0..{len(ds) - 1}")
        self.single_camera = isinstance(cameras, str)
        self.cameras = [cameras] if isinstance(cameras, str) else list(cameras or ds.camera_names)
        unknown = [c for c in self.cameras if c not in ds.camera_names]
        if unknown:
            raise ConfigError(f"{ds.path}: no camera {unknown}; the dataset has {list(ds.camera_names)}")
        if image_size is None:
            specs = {c.name: (c.height, c.width) for c in ds.manifest.cameras}
            sizes = {specs[c] for c in self.cameras}
            if len(sizes) > 1:
                raise ConfigError(f"{ds.path}: cameras {self.cameras} differ in size {sorted(sizes)}; set image_size")
            self.size = sizes.pop()
        else:
            self.size = (image_size, image_size) if isinstance(image_size, int) else tuple(image_size)
        if bounds is None:
            box = scene_bounds_of(ds)
            bounds = (box.lo, box.hi)
        self.lo, self.hi = [float(v) for v in bounds[0]], [float(v) for v in bounds[1]]
        lengths = [ds.episodes[e].length for e in self.episodes]
        self._starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        first = ds.episode(self.episodes[0]).lang_embedding
        self.lang_dim = 0 if first is None else int(np.asarray(first).shape[-1])
        names = ["ee_state"]
        for cam in self.cameras:
            names += [f"{cam}/rgb"] * rgb + [f"{cam}/pointmap"] * pointmap
            names += [f"{cam}/intrinsics", f"{cam}/extrinsics"] * rays
        self._names = names

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """(dataset episode index, frame t) of global item `index`."""
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} frame windows")
        k = int(np.searchsorted(self._starts, index, side="right") - 1)
        return self.episodes[k], int(index - self._starts[k])

    def frame_indices(self, episode: int, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`window_frames` of frame t of dataset episode `episode` under this dataset's stride and future."""
        rec = self.ds.episodes[episode]
        return window_frames(t, rec.length, self.window, self.stride, self.future, rec.keyposes)

    def _camera_arrays(self, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Per-frame (F, [n_cams,] 3, H, W) RGB / pointmap / validity arrays for the read frames."""
        out: dict[str, list[np.ndarray]] = {k: [] for k in ("rgb", "pointmap", "valid", "rays", "origin", "range")}
        for cam in self.cameras:
            if self.with_rgb:
                out["rgb"].append(encoder_rgb(arrays[f"{cam}/rgb"], self.size))
            if self.with_pointmap or self.with_rays:
                stored = arrays[f"{cam}/pointmap"]
                points = encoder_points(stored, self.size)  # one resize serves the pointmap and the rays
            if self.with_pointmap:
                pm, valid = encoder_pointmap(points, self.size, self.lo, self.hi)
                out["pointmap"].append(pm)
                out["valid"].append(valid)
            if self.with_rays:
                geometry = encoder_rays(
                    arrays[f"{cam}/intrinsics"], arrays[f"{cam}/extrinsics"], points, stored.shape[1:3], self._ray_cache
                )
                for key, value in zip(("rays", "origin", "range"), geometry):
                    out[key].append(value)
        axis = None if self.single_camera else 1
        return {k: (v[0] if axis is None else np.stack(v, axis=1)) for k, v in out.items() if v}

    def __getitem__(self, index: int) -> dict[str, Any]:
        return self.item(index, self.current_only)

    def item(self, index: int, current_only: bool = False) -> dict[str, Any]:
        """Window `index` (as `dataset[index]`). current_only: read frame t alone and repeat its arrays
        over the window, for training on cached latents, where the model sees only the current frame's
        pixels (a quarter of the reading at w = 2); such an item carries `CURRENT_ONLY` True."""
        episode, t = self.locate(int(index))
        rec = self.ds.episodes[episode]
        past, future, real_past, real_future = self.frame_indices(episode, t)
        if current_only:
            frames, inverse = np.array([t]), np.zeros(2 * self.window, np.int64)
        else:
            frames, inverse = np.unique(np.concatenate([past, future]), return_inverse=True)
        arrays = self.ds.read_frames(episode, frames, self._names)
        per_frame = self._camera_arrays(arrays)
        per_frame["ee_state"] = np.asarray(arrays["ee_state"], np.float32)
        w = self.window
        item: dict[str, Any] = {}
        for key, value in per_frame.items():
            item[f"{key}_past"] = torch.from_numpy(np.ascontiguousarray(value[inverse[:w]]))
            item[f"{key}_future"] = torch.from_numpy(np.ascontiguousarray(value[inverse[w:]]))
        item["pad_past"], item["pad_future"] = torch.from_numpy(real_past), torch.from_numpy(real_future)
        instructions = list(rec.instructions)
        item["instruction"] = instructions[index % len(instructions)] if instructions else rec.task
        item["task"], item["episode"], item["frame"] = rec.task, episode, t
        emb = self.ds.episode(episode).lang_embedding if self.lang_dim else None
        item["lang_embedding"] = (
            torch.zeros(self.lang_dim) if emb is None else torch.as_tensor(np.asarray(emb, np.float32))
        )
        if current_only:
            item[CURRENT_ONLY] = True
        return item


def collate_windows(items: list[dict[str, Any]]) -> dict[str, Any]:
    """Batch window items: tensors stacked, str fields as lists, ints as int64 tensors (default collate)."""
    return default_collate(items)
