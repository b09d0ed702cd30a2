"""The shard store: one zarr v3 group per shard, frames of its episodes concatenated per array.

Images and pointmaps are stored with one inner chunk per frame (random access to any frame)
inside zarr shards of `block` frames (few files on disk); low-dimensional arrays are one chunk
per block. A shard is written under a temporary name and renamed into place when complete, so a
reader never sees a half-written shard.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from geomola.data.frames import EpisodeMeta, Frame
from geomola.errors import InputError
from geomola.schemas.models import CameraSpec, EpisodeRecord, ShardMeta

BLOCK_FRAMES = 32
SCENE_SAMPLES_PER_FRAME = 256
_IMAGE_CODEC = BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")
_FLOAT_CODEC = BloscCodec(cname="zstd", clevel=3, shuffle="shuffle")


def shard_name(index: int) -> str:
    """File name of shard `index`."""
    return f"shard-{index:05d}.zarr"


def camera_array_names(cam: CameraSpec) -> list[str]:
    """Names of the per-camera arrays stored for `cam`."""
    names = [f"cameras/{cam.name}/rgb", f"cameras/{cam.name}/intrinsics", f"cameras/{cam.name}/extrinsics"]
    if cam.has_depth:
        names.append(f"cameras/{cam.name}/pointmap")
    return names


class ShardWriter:
    """Streams episodes into one shard; frames are buffered per block and never held whole."""

    def __init__(
        self,
        path: Path,
        shard_index: int,
        cameras: list[CameraSpec],
        n_arms: int,
        joint_dim: int,
        extras: dict[str, tuple[int, ...]],
        block: int = BLOCK_FRAMES,
        seed: int = 0,
    ):
        self.final_path = Path(path)
        self.tmp_path = self.final_path.with_name(self.final_path.name + f".tmp-{os.getpid()}")
        if self.tmp_path.exists():
            shutil.rmtree(self.tmp_path)
        self.shard_index = shard_index
        self.cameras = cameras
        self.block = block
        self.rng = np.random.default_rng(seed + 7919 * shard_index)
        self.group = zarr.open_group(str(self.tmp_path), mode="w", zarr_format=3)
        self.frame_shapes: dict[str, tuple[tuple[int, ...], str]] = {
            "ee_pose": ((n_arms, 7), "float32"),
            "gripper": ((n_arms,), "float32"),
            "gripper_raw": ((n_arms,), "float32"),
            "joints": ((joint_dim,), "float32"),
        }
        for name, shape in extras.items():
            self.frame_shapes[f"extras/{name}"] = (tuple(shape), "float32")
        for cam in cameras:
            h, w = cam.height, cam.width
            self.frame_shapes[f"cameras/{cam.name}/rgb"] = ((h, w, 3), "uint8")
            self.frame_shapes[f"cameras/{cam.name}/intrinsics"] = ((3, 3), "float32")
            self.frame_shapes[f"cameras/{cam.name}/extrinsics"] = ((4, 4), "float32")
            if cam.has_depth:
                self.frame_shapes[f"cameras/{cam.name}/pointmap"] = ((h, w, 3), "float16")
        self.arrays = {name: self._create(name, shape, dtype) for name, (shape, dtype) in self.frame_shapes.items()}
        self.buffers: dict[str, list[np.ndarray]] = {name: [] for name in self.arrays}
        self.flushed = 0
        self.num_frames = 0
        self.records: list[EpisodeRecord] = []
        self.lang_embeddings: list[np.ndarray | None] = []
        self.scene_samples: list[np.ndarray] = []

    def _create(self, name: str, frame_shape: tuple[int, ...], dtype: str):
        """Create an empty growable array; images get one inner chunk per frame."""
        is_image = len(frame_shape) == 3
        chunks = (1, *frame_shape) if is_image else (self.block, *frame_shape)
        return self.group.create_array(
            name,
            shape=(0, *frame_shape),
            dtype=dtype,
            chunks=chunks,
            shards=(self.block, *frame_shape) if is_image else None,
            compressors=_IMAGE_CODEC if dtype == "uint8" else _FLOAT_CODEC,
            fill_value=0,
        )

    def add_episode(self, meta: EpisodeMeta, frames: Iterable[Frame]) -> EpisodeRecord:
        """Append one episode; raises InputError (naming the source) on any shape mismatch."""
        start = self.num_frames
        count = 0
        for frame in frames:
            self._append_frame(frame, meta.source_path)
            count += 1
        if count != meta.length:
            raise InputError(meta.source_path, f"expected {meta.length} frames, the reader produced {count}")
        record = EpisodeRecord(
            index=len(self.records),
            shard=self.shard_index,
            frame_start=start,
            length=count,
            source_path=meta.source_path,
            task=meta.task,
            instructions=list(meta.instructions),
            variation=meta.variation,
            keyposes=[int(k) for k in meta.keyposes],
            has_lang_embedding=meta.lang_embedding is not None,
            extra=meta.extra,
        )
        for k in record.keyposes:
            if not 0 <= k < count:
                raise InputError(meta.source_path, f"keypose {k} outside the episode's {count} frames")
        self.records.append(record)
        self.lang_embeddings.append(meta.lang_embedding)
        return record

    def _frame_arrays(self, frame: Frame) -> dict[str, np.ndarray]:
        """Flatten a Frame into the store's array names."""
        out = {
            "ee_pose": frame.ee_pose,
            "gripper": frame.gripper,
            "gripper_raw": frame.gripper_raw,
            "joints": frame.joints,
        }
        for name, value in frame.extras.items():
            out[f"extras/{name}"] = value
        for cam in self.cameras:
            if cam.name not in frame.cameras:
                raise KeyError(f"camera {cam.name!r} missing from frame")
            cf = frame.cameras[cam.name]
            out[f"cameras/{cam.name}/rgb"] = cf.rgb
            out[f"cameras/{cam.name}/intrinsics"] = cf.intrinsics
            out[f"cameras/{cam.name}/extrinsics"] = cf.extrinsics
            if cam.has_depth:
                out[f"cameras/{cam.name}/pointmap"] = cf.pointmap
        return out

    def _append_frame(self, frame: Frame, source: str) -> None:
        """Check one frame's shapes against the shard's layout and buffer it."""
        try:
            values = self._frame_arrays(frame)
        except KeyError as exc:
            raise InputError(source, str(exc.args[0])) from None
        if set(values) != set(self.frame_shapes):
            missing = sorted(set(self.frame_shapes) - set(values))
            unknown = sorted(set(values) - set(self.frame_shapes))
            raise InputError(source, f"frame arrays differ from the dataset layout: missing {missing}, unknown {unknown}")
        for name, value in values.items():
            shape, dtype = self.frame_shapes[name]
            value = np.asarray(value)
            if value.shape != shape:
                raise InputError(source, f"{name} has shape {value.shape}, expected {shape} (frame {self.num_frames})")
            self.buffers[name].append(value.astype(dtype, copy=False))
        for cam in self.cameras:
            if cam.has_depth:
                self._sample_scene(values[f"cameras/{cam.name}/pointmap"])
        self.num_frames += 1
        if self.num_frames - self.flushed >= self.block:
            self._flush()

    def _sample_scene(self, pointmap: np.ndarray) -> None:
        """Keep a seeded random subset of valid points for the dataset's scene statistics."""
        pts = pointmap.reshape(-1, 3)
        valid = np.flatnonzero(np.isfinite(pts).all(axis=1))
        if valid.size:
            pick = self.rng.choice(valid, size=min(SCENE_SAMPLES_PER_FRAME, valid.size), replace=False)
            self.scene_samples.append(pts[pick].astype(np.float32))

    def _flush(self) -> None:
        """Write the buffered frames as one block-aligned slab per array."""
        n = self.num_frames - self.flushed
        if n == 0:
            return
        for name, arr in self.arrays.items():
            slab = np.stack(self.buffers[name])
            arr.resize((self.num_frames, *arr.shape[1:]))
            arr[self.flushed : self.num_frames] = slab
            self.buffers[name].clear()
        self.flushed = self.num_frames

    def mark(self) -> tuple[int, int, int]:
        """A point to roll back to if the next episode turns out to be bad."""
        return self.num_frames, len(self.records), len(self.scene_samples)

    def rollback(self, mark: tuple[int, int, int]) -> None:
        """Forget every frame and record added after `mark` (a failed episode)."""
        frames, records, samples = mark
        keep = max(0, frames - self.flushed)
        for buf in self.buffers.values():
            del buf[keep:]
        if self.flushed > frames:
            for arr in self.arrays.values():
                arr.resize((frames, *arr.shape[1:]))
            self.flushed = frames
        self.num_frames = frames
        del self.records[records:], self.lang_embeddings[records:], self.scene_samples[samples:]

    def close(self, skipped: list | None = None) -> ShardMeta:
        """Flush, write the episode records and rename the shard into place."""
        self._flush()
        embeddings = [e for e in self.lang_embeddings if e is not None]
        if embeddings:
            dim = embeddings[0].reshape(-1).shape[0]
            table = np.zeros((len(self.records), dim), np.float32)
            for i, e in enumerate(self.lang_embeddings):
                if e is not None:
                    table[i] = np.asarray(e, np.float32).reshape(-1)
            self.group.create_array("lang_embedding", data=table, compressors=_FLOAT_CODEC)
        samples = np.concatenate(self.scene_samples) if self.scene_samples else np.zeros((0, 3), np.float32)
        self.group.create_array("scene_sample", data=samples, compressors=_FLOAT_CODEC)
        meta = ShardMeta(episodes=self.records, num_frames=self.num_frames, skipped=skipped or [])
        self.group.attrs["geomola"] = meta.model_dump(mode="json")
        if self.final_path.exists():
            shutil.rmtree(self.final_path)
        os.replace(self.tmp_path, self.final_path)
        return meta

    def abort(self) -> None:
        """Remove the temporary shard after a failure."""
        shutil.rmtree(self.tmp_path, ignore_errors=True)


class ShardReader:
    """Random access to the arrays of one finished shard."""

    def __init__(self, path: Path):
        self.path = Path(path)
        try:
            self.group = zarr.open_group(str(self.path), mode="r", zarr_format=3)
            self.meta = ShardMeta.model_validate(self.group.attrs["geomola"])
        except Exception as exc:  # noqa: BLE001 - any failure means an unreadable shard
            raise InputError(self.path, f"not a readable GeoMoLa shard ({exc})") from None
        self._arrays: dict[str, zarr.Array] = {}

    def array(self, name: str) -> zarr.Array:
        """The zarr array `name` (e.g. 'cameras/front/rgb', 'ee_pose'), opened once."""
        if name not in self._arrays:
            try:
                self._arrays[name] = self.group[name]
            except KeyError:
                raise InputError(self.path, f"has no array {name!r}") from None
        return self._arrays[name]

    def has(self, name: str) -> bool:
        """Whether the shard stores array `name`."""
        try:
            self.array(name)
        except InputError:
            return False
        return True

    def read(self, name: str, rows) -> np.ndarray:
        """Rows of an array by shard-level frame indices (int, slice or sorted index array)."""
        arr = self.array(name)
        if isinstance(rows, (int, np.integer, slice)):
            return np.asarray(arr[rows])
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size and np.all(np.diff(rows) == 1):
            return np.asarray(arr[int(rows[0]) : int(rows[-1]) + 1])
        return np.asarray(arr.get_orthogonal_selection((rows,) + (slice(None),) * (arr.ndim - 1)))
