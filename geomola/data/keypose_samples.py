"""Keypose samples for the policy: (observation, proprioception, keypose history) -> target.

As in 3D Diffuser Actor, the observations are the start frame and every keypose but the last
(optionally also every few frames in between, `dense_stride`), and the target is the next
keypose. In keypose mode the target is that pose (horizon 1); in
trajectory mode it is the path from the current frame to the next keypose resampled to the
horizon (cubic in position, slerp in rotation, step in gripper), both ends included.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset as TorchDataset

from geomola.data.view_cache import ViewCache
from geomola.errors import ConfigError, InputError
from geomola.geometry.trajectory import PositionNormalizer, resample_path


@dataclass(frozen=True)
class SampleRef:
    """One sample: episode, observed frame, target keypose frame, the earlier keyposes, and the
    target's place in the episode's keypose list (0: the first keypose)."""

    episode: int
    frame: int
    target: int
    history: tuple[int, ...]
    target_index: int = 0


def keypose_pairs(keyposes: Sequence[int], length: int, dense_stride: int = 0) -> list[tuple[int, int]]:
    """(observed frame, next keypose) pairs: the start frame and each keypose but the last as observations.

    dense_stride > 0 also observes every dense_stride-th frame inside each segment (same target):
    more arm states per keypose than 3D Diffuser Actor's keyframes alone, for small demo sets.
    """
    if dense_stride < 0:
        raise ConfigError(f"dense_stride must be >= 0, got {dense_stride}")
    keys = sorted({int(k) for k in keyposes if 0 <= int(k) < length})
    points = sorted({0, *keys})
    pairs = []
    for a, b in zip(points[:-1], points[1:]):
        observed = range(a, b, dense_stride) if dense_stride else (a,)
        pairs.extend((f, b) for f in observed)
    return pairs


def resize_views(rgb: np.ndarray, pointmap: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Resize one view to size x size: RGB by area/linear, the pointmap by nearest (no mixing with NaN)."""
    if rgb.shape[:2] == (size, size):
        return rgb, pointmap
    interp = cv2.INTER_AREA if rgb.shape[0] > size else cv2.INTER_LINEAR
    return (
        cv2.resize(rgb, (size, size), interpolation=interp),
        cv2.resize(pointmap, (size, size), interpolation=cv2.INTER_NEAREST),
    )


def policy_views(rgbs: Sequence[np.ndarray], pointmaps: Sequence[np.ndarray]) -> dict[str, torch.Tensor]:
    """The policy's view input from per-camera uint8 RGB (H, W, 3) and metric pointmaps (H, W, 3, NaN
    invalid): rgb float32 (n_cams, 3, H, W) in [0, 1], pointmap (n_cams, 3, H, W) with 0 where invalid,
    valid bool (n_cams, H, W). The one conversion training, the webdataset augmentation and
    `Policy.act` share."""
    rgb = torch.from_numpy(np.stack(rgbs)).permute(0, 3, 1, 2).float() / 255.0
    pm = torch.from_numpy(np.stack(pointmaps)).permute(0, 3, 1, 2)
    valid = torch.isfinite(pm).all(dim=1)
    return {"rgb": rgb, "pointmap": torch.nan_to_num(pm, nan=0.0, posinf=0.0, neginf=0.0), "valid": valid}


def rescale_crop(rgb: np.ndarray, pointmap: np.ndarray, scale: float, rng: np.random.Generator):
    """Joint augmentation: rescale RGB and pointmap by `scale`, then crop or pad back to the size."""
    size = rgb.shape[0]
    s = max(1, int(round(size * scale)))
    rgb_s, pm_s = resize_views(rgb, pointmap, s)
    if s >= size:
        y, x = rng.integers(0, s - size + 1, size=2)
        return rgb_s[y : y + size, x : x + size], pm_s[y : y + size, x : x + size]
    y, x = rng.integers(0, size - s + 1, size=2)
    rgb_o = np.zeros((size, size, 3), rgb.dtype)
    pm_o = np.full((size, size, 3), np.nan, np.float32)
    rgb_o[y : y + s, x : x + s] = rgb_s
    pm_o[y : y + s, x : x + s] = pm_s
    return rgb_o, pm_o


class KeyposeSampleDataset(TorchDataset):
    """Map-style dataset of keypose samples over chosen episodes of a converted dataset."""

    def __init__(
        self,
        ds: Any,
        episodes: Sequence[int] | None = None,
        mode: str = "keypose",
        horizon: int = 20,
        history: int = 3,
        dense_stride: int = 0,
        cameras: Sequence[str] | None = None,
        image_size: int | None = None,
        augment: bool = False,
        scale_range: tuple[float, float] = (0.75, 1.25),
        seed: int | None = None,
        cache_bytes: int = 0,
    ):
        """`cache_bytes`: budget of the in-memory cache of decoded, resized views (0: decode every draw)."""
        if mode not in ("keypose", "trajectory"):
            raise ConfigError(f"KeyposeSampleDataset: mode must be 'keypose' or 'trajectory', got {mode!r}")
        self.ds = ds
        self.mode = mode
        self.horizon = 1 if mode == "keypose" else int(horizon)
        self.history = int(history)
        self.cameras = list(cameras) if cameras is not None else list(ds.camera_names)
        missing = [c for c in self.cameras if c not in ds.camera_names]
        if missing:
            raise InputError(ds.path, f"has no camera(s) {missing}; it has {ds.camera_names}")
        self.image_size = image_size
        self.augment = augment
        self.scale_range = scale_range
        self.seed = seed
        self.epoch = 0
        self.episodes = list(range(len(ds))) if episodes is None else [int(e) for e in episodes]
        self.samples: list[SampleRef] = []
        for e in self.episodes:
            rec = ds.episodes[e]
            keys = sorted(int(k) for k in rec.keyposes)
            order = {k: i for i, k in enumerate(sorted({k for k in keys if 0 <= k < rec.length}))}
            for frame, target in keypose_pairs(keys, rec.length, dense_stride):
                past = tuple(k for k in keys if k < frame)[-self.history :] if self.history else ()
                self.samples.append(SampleRef(e, frame, target, past, order[target]))
        self._states: dict[int, np.ndarray] = {}
        self._views_cache = ViewCache(cache_bytes)

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        """With a fixed seed, change the augmentation draws (a function of seed, epoch and index)."""
        self.epoch = int(epoch)

    def normalizer(self, margin: float = 0.05) -> PositionNormalizer:
        """Position normaliser from the dataset's workspace bounds plus `margin` metres."""
        return PositionNormalizer.from_statistics(self.ds.statistics, margin)

    def _rng(self, index: int) -> np.random.Generator:
        """Draws of one item: from (seed, epoch, index) when seeded, else from torch's RNG (which the
        trainer seeds per rank and worker and restores on resume)."""
        if self.seed is not None:
            return np.random.default_rng([self.seed, self.epoch, index])
        if not self.augment:
            return np.random.default_rng(index)
        return np.random.default_rng(int(torch.randint(0, 2**62, ())))

    def _ee_state(self, episode: int) -> np.ndarray:
        if episode not in self._states:
            self._states[episode] = np.asarray(self.ds.episode(episode)["ee_state"], np.float32)
        return self._states[episode]

    def _decoded(self, ep: Any, cam: str, frame: int) -> tuple[np.ndarray, np.ndarray]:
        rgb, pm = ep.rgb(cam, frame), ep.pointmap(cam, frame).astype(np.float32)
        if self.image_size is not None:
            rgb, pm = resize_views(rgb, pm, self.image_size)
        return rgb, pm

    def _views(self, episode: int, ep: Any, frame: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        rgbs, pms = [], []
        for cam in self.cameras:
            rgb, pm = self._views_cache.get((episode, cam, frame), lambda: self._decoded(ep, cam, frame))  # noqa: B023
            if self.augment:
                rgb, pm = rescale_crop(rgb, pm, float(rng.uniform(*self.scale_range)), rng)
            rgbs.append(rgb)
            pms.append(pm)
        if len({r.shape for r in rgbs}) > 1:
            raise InputError(self.ds.path, f"cameras {self.cameras} differ in size; set image_size")
        return policy_views(rgbs, pms)

    def _target(self, states: np.ndarray, ref: SampleRef) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.mode == "keypose":
            s = states[ref.target][None]
            return s[..., :3], s[..., 3:7], s[..., 7]
        path = states[ref.frame : ref.target + 1]
        return resample_path(path[..., :3], path[..., 3:7], path[..., 7], self.horizon)

    def __getitem__(self, index: int) -> dict[str, Any]:
        ref = self.samples[index]
        rng = self._rng(index)
        ep = self.ds.episode(ref.episode)
        states = self._ee_state(ref.episode)
        n_arms = states.shape[1]
        hist = np.repeat(states[ref.frame][None], self.history, axis=0)
        hist_valid = np.zeros(self.history, dtype=bool)
        if ref.history:
            hist[self.history - len(ref.history) :] = states[list(ref.history)]
            hist_valid[self.history - len(ref.history) :] = True
        pos, rot, grip = self._target(states, ref)
        instructions = ep.instructions
        if not instructions:
            text = ""
        else:
            text = instructions[int(rng.integers(len(instructions)))] if self.augment else instructions[0]
        out: dict[str, Any] = self._views(ref.episode, ep, ref.frame, rng)
        out.update(
            ee_state=torch.from_numpy(states[ref.frame].copy()),
            history=torch.from_numpy(hist.reshape(self.history, n_arms, 8)),
            history_valid=torch.from_numpy(hist_valid),
            target_position=torch.as_tensor(pos, dtype=torch.float32),
            target_rotation=torch.as_tensor(rot, dtype=torch.float32),
            target_gripper=torch.as_tensor(grip, dtype=torch.float32),
            instruction=text,
            task=ep.task,
            episode=ref.episode,
            frame=ref.frame,
            target_frame=ref.target,
            keypose_index=ref.target_index,
        )
        emb = ep.lang_embedding
        if emb is not None:
            out["lang_embedding"] = torch.from_numpy(np.asarray(emb, np.float32))
        return out
