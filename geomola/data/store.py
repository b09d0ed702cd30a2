"""The shard store: one zarr v3 group per shard, frames of its episodes concatenated per array.

Images and pointmaps are stored with one inner chunk per frame (random access to any frame)
inside zarr shards of `block` frames (few files on disk); low-dimensional arrays are one chunk
per block. Every chunk and every shard file's index carry a crc32c (geomola.data.checksums). A shard is written under a temporary name and renamed into place when complete, so a
reader never sees a half-written shard.
"""

from __future__ import annotations

import json
import os
import shutil
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numcodecs
import numpy as np
import torch
import zarr

from geomola.data.camera_storage import CameraMatrices, geometry_array, geometry_shape, sampled_points, stored_camera
from geomola.data.checksums import CRC_BYTES, ChecksumMismatch, has_chunk_checksums, seal, unseal
from geomola.data.frames import EpisodeMeta, Frame
from geomola.data.stage_times import stage
from geomola.data.zarr_files import (
    array_metadata,
    sharded_codecs,
    write_array,
    write_group,
    write_groups_above,
    write_json,
)
from geomola.errors import InputError
from geomola.schemas.models import CameraSpec, EpisodeRecord, ShardMeta

BLOCK_FRAMES = 32
SCENE_SAMPLES_PER_FRAME = 256
IMAGE_BLOSC = {"cname": "lz4", "clevel": 5, "shuffle": "shuffle"}
LOWDIM_BLOSC = {"cname": "zstd", "clevel": 3, "shuffle": "shuffle"}
LOWDIM_CHUNK_ROWS = 4096
SCENE_CHUNK_ROWS = 65536
_EMPTY = np.iinfo(np.uint64).max


def shard_name(index: int) -> str:
    """File name of shard `index`."""
    return f"shard-{index:05d}.zarr"


def frame_layout(
    cameras: list[CameraSpec], n_arms: int, joint_dim: int, extras: dict[str, tuple[int, ...]]
) -> dict[str, tuple[tuple[int, ...], str]]:
    """Every per-frame array of a dataset: name -> (frame shape, dtype)."""
    shapes: dict[str, tuple[tuple[int, ...], str]] = {
        "ee_pose": ((n_arms, 7), "float32"),
        "gripper": ((n_arms,), "float32"),
        "gripper_raw": ((n_arms,), "float32"),
        "joints": ((joint_dim,), "float32"),
    }
    for name, shape in extras.items():
        shapes[f"extras/{name}"] = (tuple(shape), "float32")
    for cam in cameras:
        h, w = cam.height, cam.width
        shapes[f"cameras/{cam.name}/rgb"] = ((h, w, 3), "uint8")
        shapes[f"cameras/{cam.name}/intrinsics"] = ((3, 3), "float32")
        shapes[f"cameras/{cam.name}/extrinsics"] = ((4, 4), "float32")
        if cam.has_depth:
            shapes[geometry_array(cam)] = (geometry_shape(cam), "float16")
    return shapes


def is_image_array(name: str) -> bool:
    """Images, pointmaps and depth get one inner chunk per frame; everything else is low-dim."""
    return name.endswith(("/rgb", "/pointmap", "/depth"))


@dataclass
class EncodedFrame:
    """A frame checked against the layout, images already compressed (done in worker processes)."""

    images: dict[str, bytes | memoryview]
    low_dim: dict[str, np.ndarray]
    scene_sample: np.ndarray
    spill: str | None = None  # set while the image bytes wait in a worker's spill file


class FrameEncoder:
    """Checks frames against the dataset layout and compresses their images; picklable."""

    def __init__(
        self, cameras: list[CameraSpec], n_arms: int, joint_dim: int, extras: dict[str, tuple[int, ...]], seed: int = 0
    ):
        self.cameras = cameras
        self.shapes = frame_layout(cameras, n_arms, joint_dim, extras)
        self.seed = seed
        self._blosc = numcodecs.Blosc(
            cname=IMAGE_BLOSC["cname"], clevel=IMAGE_BLOSC["clevel"], shuffle=numcodecs.Blosc.SHUFFLE
        )
        self._cameras = CameraMatrices()

    def _flatten(self, frame: Frame, source: str, index: int) -> dict[str, np.ndarray]:
        """A Frame as the store's array names, each camera resized and its points in the stored geometry."""
        out = {
            "ee_pose": frame.ee_pose,
            "gripper": frame.gripper,
            "gripper_raw": frame.gripper_raw,
            "joints": frame.joints,
        }
        out.update({f"extras/{k}": v for k, v in frame.extras.items()})
        for cam in self.cameras:
            cf = frame.cameras.get(cam.name)
            if cf is None:
                raise InputError(source, f"camera {cam.name!r} missing from frame")
            out.update({f"cameras/{cam.name}/{k}": v for k, v in stored_camera(cf, cam, source, index).items()})
        return out

    def encode(self, frame: Frame, source: str, index: int) -> EncodedFrame:
        """Check shapes (InputError naming `source` and the frame), compress images, sample points."""
        with stage("encode"):  # what the stages inside leave: layout checks, resizing, dtypes
            return self._encode(frame, source, index)

    def _encode(self, frame: Frame, source: str, index: int) -> EncodedFrame:
        values = self._flatten(frame, source, index)
        if set(values) != set(self.shapes):
            missing, unknown = sorted(set(self.shapes) - set(values)), sorted(set(values) - set(self.shapes))
            raise InputError(
                source, f"frame {index}: arrays differ from the dataset layout: missing {missing}, unknown {unknown}"
            )
        images, low_dim, typed = {}, {}, {}
        for name, value in values.items():
            shape, dtype = self.shapes[name]
            value = np.asarray(value)
            if value.shape != shape:
                raise InputError(source, f"frame {index}: {name} has shape {value.shape}, expected {shape}")
            typed[name] = value = _as_dtype(value, dtype)
            if is_image_array(name):
                with stage("compress"):
                    images[name] = seal(self._blosc.encode(value))  # zarr's crc32c codec layout
            else:
                low_dim[name] = value
        with stage("statistics"):
            samples = [
                self._sample(
                    typed[geometry_array(cam)],
                    typed[f"cameras/{cam.name}/intrinsics"],
                    typed[f"cameras/{cam.name}/extrinsics"],
                    source,
                    index,
                )
                for cam in self.cameras
                if cam.has_depth
            ]
        scene = np.concatenate(samples) if samples else np.zeros((0, 3), np.float32)
        return EncodedFrame(images=images, low_dim=low_dim, scene_sample=scene)

    def _sample(self, stored: np.ndarray, K: np.ndarray, c2w: np.ndarray, source: str, index: int) -> np.ndarray:
        """A strided subset of valid world points with a seeded offset, for the scene statistics: of the stored
        pointmap, or of the stored depth back-projected at the picked pixels (as a reader derives them)."""
        pixels = stored.shape[0] * stored.shape[1]
        stride = max(1, pixels // SCENE_SAMPLES_PER_FRAME)
        offset = zlib.crc32(f"{self.seed}:{source}:{index}".encode()) % stride
        if stored.ndim == 3:
            picked = stored.reshape(-1, 3)[offset::stride].astype(np.float32)
        else:
            picked = sampled_points(stored, np.arange(offset, pixels, stride), self._cameras(K, c2w))
        return picked[np.isfinite(picked[:, 0])]


_TORCH_SERIAL_ELEMENTS = 32768  # below torch's parallel grain size: one thread, no pool contention


def _as_dtype(value: np.ndarray, dtype: str) -> np.ndarray:
    """C-contiguous `value` in `dtype`; float16 <-> float32 goes through torch (5-8x numpy's speed),
    in slices small enough to stay single-threaded (loader workers and converters run in parallel)."""
    want = np.dtype(dtype)
    if want == value.dtype or {want.char, value.dtype.char} != {"e", "f"}:  # not float16 <-> float32
        return np.ascontiguousarray(value, dtype=want)
    with stage("half"):
        flat = np.ascontiguousarray(value).reshape(-1)
        out = np.empty(flat.shape, dtype)
        src, dst = torch.from_numpy(flat), torch.from_numpy(out)
        for i in range(0, flat.size, _TORCH_SERIAL_ELEMENTS):
            dst[i : i + _TORCH_SERIAL_ELEMENTS].copy_(src[i : i + _TORCH_SERIAL_ELEMENTS])
        return out.reshape(value.shape)


def half_to_float(value: np.ndarray) -> np.ndarray:
    """float16 array to float32, fast (pointmaps are stored in half precision)."""
    return _as_dtype(value, "float32")


class ShardWriter:
    """Streams encoded frames into one shard; only the current block of each image is in memory.

    Image arrays are written as zarr v3 `sharding_indexed` shard files directly (one per block
    of frames, one blosc-compressed inner chunk per frame): zarr's own write path costs 5x the
    compression itself at these image sizes (benchmarks/convert.py). zarr reads them natively.
    """

    def __init__(self, path: Path, shard_index: int, encoder: FrameEncoder, block: int = BLOCK_FRAMES):
        self.final_path = Path(path)
        self.tmp_path = self.final_path.with_name(self.final_path.name + f".tmp-{os.getpid()}")
        if self.tmp_path.exists():
            shutil.rmtree(self.tmp_path)
        self.tmp_path.mkdir(parents=True)
        self.shard_index = shard_index
        self.encoder = encoder
        self.block = block
        self.image_names = [n for n in encoder.shapes if is_image_array(n)]
        self.pending: dict[str, list[bytes]] = {n: [] for n in self.image_names}
        self.low_dim: dict[str, list[np.ndarray]] = {n: [] for n in encoder.shapes if not is_image_array(n)}
        self.blocks_written = 0
        self.num_frames = 0
        self.records: list[EpisodeRecord] = []
        self.lang_embeddings: list[np.ndarray | None] = []
        self.scene_samples: list[np.ndarray] = []

    def _block_file(self, name: str, block: int) -> Path:
        """Path of the shard file of `block` for image array `name` (zarr's default chunk keys)."""
        return self.tmp_path / name / "c" / str(block) / "0" / "0" / "0"

    def _write_block(self, name: str, block: int, chunks: list[bytes]) -> None:
        """One zarr v3 shard file: inner chunks back to back, then the (offset, nbytes) index."""
        index = np.full((self.block, 2), _EMPTY, dtype="<u8")
        offset = 0
        for i, c in enumerate(chunks):
            index[i] = (offset, len(c))
            offset += len(c)
        index_bytes = index.tobytes()
        path = self._block_file(name, block)
        with stage("write"):
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "wb") as f:
                f.writelines(chunks)  # no joined copy of the block: a fresh mapping of megabytes to fault in
                f.write(seal(index_bytes))

    def _read_block(self, name: str, block: int, count: int) -> list[bytes]:
        """The first `count` inner chunks of a written block (to roll back into its middle)."""
        data = self._block_file(name, block).read_bytes()
        index = np.frombuffer(data[-16 * self.block - 4 : -4], dtype="<u8").reshape(self.block, 2)
        return [data[int(o) : int(o) + int(n)] for o, n in index[:count]]

    def add_episode(self, meta: EpisodeMeta, frames: Iterable[EncodedFrame]) -> EpisodeRecord:
        """Append one episode; raises InputError (naming the source) on a bad or short episode."""
        start = self.num_frames
        count = 0
        for frame in frames:
            self._append(frame)
            count += 1
        if count != meta.length:
            raise InputError(meta.source_path, f"expected {meta.length} frames, the reader produced {count}")
        for k in meta.keyposes:
            if not 0 <= k < count:
                raise InputError(meta.source_path, f"keypose {k} outside the episode's {count} frames")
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
        self.records.append(record)
        self.lang_embeddings.append(meta.lang_embedding)
        return record

    def _append(self, frame: EncodedFrame) -> None:
        """Buffer one encoded frame; write every image block as soon as it is full."""
        with stage("write"):
            self._buffer(frame)

    def _buffer(self, frame: EncodedFrame) -> None:
        for name, value in frame.low_dim.items():
            self.low_dim[name].append(value)
        for name, data in frame.images.items():
            self.pending[name].append(data)
        self.scene_samples.append(frame.scene_sample)
        self.num_frames += 1
        if self.num_frames % self.block == 0:
            for name in self.image_names:
                self._write_block(name, self.blocks_written, self.pending[name])
                self.pending[name] = []
            self.blocks_written += 1

    def mark(self) -> tuple[int, int]:
        """A point to roll back to if the next episode turns out to be bad."""
        return self.num_frames, len(self.records)

    def rollback(self, mark: tuple[int, int]) -> None:
        """Forget every frame and record added after `mark` (a failed episode)."""
        frames, records = mark
        block, within = divmod(frames, self.block)
        for name in self.image_names:
            if block < self.blocks_written:
                self.pending[name] = self._read_block(name, block, within)
                for b in range(block, self.blocks_written):
                    self._block_file(name, b).unlink()
            else:
                del self.pending[name][within:]
        self.blocks_written = min(self.blocks_written, block)
        for values in self.low_dim.values():
            del values[frames:]
        del self.scene_samples[frames:]
        self.num_frames = frames
        del self.records[records:], self.lang_embeddings[records:]

    def close(self, skipped: list | None = None) -> ShardMeta:
        """Write the last block, the array metadata and the episode records; rename into place."""
        with stage("write"):
            return self._close(skipped)

    def _close(self, skipped: list | None) -> ShardMeta:
        if self.num_frames % self.block:
            for name in self.image_names:
                self._write_block(name, self.blocks_written, self.pending[name])
        root, n = self.tmp_path, self.num_frames
        for name, (shape, dtype) in self.encoder.shapes.items():
            write_groups_above(root, name)
            if is_image_array(name):
                codecs = sharded_codecs(dtype, shape, IMAGE_BLOSC)
                write_json(root / name / "zarr.json", array_metadata((n, *shape), dtype, (self.block, *shape), codecs))
            else:
                data = np.stack(self.low_dim[name]) if n else np.zeros((0, *shape), dtype)
                write_array(root / name, data.astype(dtype), min(LOWDIM_CHUNK_ROWS, n), **LOWDIM_BLOSC)
        embeddings = [e for e in self.lang_embeddings if e is not None]
        if embeddings:
            table = np.zeros((len(self.records), np.asarray(embeddings[0]).size), np.float32)
            for i, e in enumerate(self.lang_embeddings):
                if e is not None:
                    table[i] = np.asarray(e, np.float32).reshape(-1)
            write_array(root / "lang_embedding", table, len(table), **LOWDIM_BLOSC)
        samples = np.concatenate(self.scene_samples) if self.scene_samples else np.zeros((0, 3), np.float32)
        write_array(root / "scene_sample", samples.astype(np.float32), SCENE_CHUNK_ROWS, **LOWDIM_BLOSC)
        meta = ShardMeta(episodes=self.records, num_frames=n, skipped=skipped or [])
        write_group(root, {"geomola": meta.model_dump(mode="json")})
        if self.final_path.exists():
            shutil.rmtree(self.final_path)
        os.replace(self.tmp_path, self.final_path)
        return meta

    def abort(self) -> None:
        """Remove the temporary shard after a failure."""
        shutil.rmtree(self.tmp_path, ignore_errors=True)


class ShardReader:
    """Random access to the arrays of one finished shard.

    Low-dimensional arrays are read whole once and kept (they are small). Image arrays written by
    ShardWriter are read frame by frame straight from their zarr v3 shard files (index cached per
    block, one pread and one blosc decompress per frame): zarr's generic path costs milliseconds
    per call, which a data loader cannot afford. Any other layout falls back to zarr.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        try:
            self.group = zarr.open_group(str(self.path), mode="r", zarr_format=3)
            self.meta = ShardMeta.model_validate(self.group.attrs["geomola"])
        except Exception as exc:  # noqa: BLE001 - any failure means an unreadable shard
            raise InputError(self.path, f"not a readable GeoMoLa shard ({exc})") from None
        self._arrays: dict[str, zarr.Array] = {}
        self._low_dim: dict[str, np.ndarray] = {}
        self._fast: dict[str, tuple[int, tuple[int, ...], np.dtype, bool] | None] = {}
        self._plain: dict[str, tuple[tuple[int, ...], np.dtype, int] | None] = {}
        self._index: dict[tuple[str, int], tuple[Path, np.ndarray]] = {}  # per block: its file and chunk index

    def __getstate__(self) -> dict:
        """Pickle as the path only (DataLoader workers reopen the shard themselves)."""
        return {"path": self.path}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"])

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

    def _fast_layout(self, name: str) -> tuple[int, tuple[int, ...], np.dtype, bool] | None:
        """(frames per shard file, frame shape, dtype, chunks checksummed) when `name` is in ShardWriter's layout
        (with a crc32c per inner chunk since schema 1.1, without before)."""
        if name not in self._fast:
            arr = self.array(name)
            layout = None
            shards = getattr(arr, "shards", None)
            if (
                is_image_array(name)
                and shards is not None
                and arr.chunks == (1, *arr.shape[1:])
                and shards[1:] == arr.shape[1:]
            ):
                codecs = arr.metadata.codecs
                inner = getattr(codecs[0], "codecs", ())
                index_codecs = [type(c).__name__ for c in getattr(codecs[0], "index_codecs", ())]
                loc = str(getattr(getattr(codecs[0], "index_location", None), "value", ""))
                sealed = has_chunk_checksums(inner)
                if (
                    len(inner) == 2 + sealed
                    and type(inner[1]).__name__ == "BloscCodec"
                    and index_codecs == ["BytesCodec", "Crc32cCodec"]
                    and loc == "end"
                ):
                    layout = (shards[0], tuple(arr.shape[1:]), np.dtype(arr.dtype), sealed)
            self._fast[name] = layout
        return self._fast[name]

    def locate(self, row: int) -> str:
        """Shard row `row` as 'episode E frame F (shard row R)', for error messages."""
        for rec in self.meta.episodes:
            if rec.frame_start <= row < rec.frame_start + rec.length:
                return f"episode {rec.index} frame {row - rec.frame_start} (shard row {row})"
        return f"shard row {row}"

    def _read_frame(self, name: str, row: int, layout: tuple[int, tuple[int, ...], np.dtype, bool]) -> np.ndarray:
        """One frame of an image array decoded from its shard file, the crc32c of its index and chunk checked."""
        per_file, shape, dtype, sealed = layout
        block, within = divmod(row, per_file)
        key = (name, block)
        cached = self._index.get(key)
        path = cached[0] if cached else self.path / name / "c" / str(block) / "0" / "0" / "0"
        try:
            with open(path, "rb") as f:
                if cached is None:
                    cached = self._index[key] = (path, self._block_index(f, path, name, block, per_file))
                index = cached[1]
                offset, nbytes = index[within]
                if offset == _EMPTY:
                    return np.zeros(shape, dtype)
                f.seek(int(offset))
                data = f.read(int(nbytes))
        except OSError as exc:
            raise InputError(path, f"{name} {self.locate(row)}: cannot be read ({exc.strerror or exc})") from None
        out = np.empty(shape, dtype)
        try:
            numcodecs.blosc.decompress(unseal(data) if sealed else data, out)
        except ChecksumMismatch as exc:
            raise InputError(path, f"{name} {self.locate(row)}: {exc}") from None
        except (RuntimeError, ValueError) as exc:
            raise InputError(
                path, f"{name} {self.locate(row)}: cannot be decompressed ({exc}; the file is corrupt)"
            ) from None
        return out

    def _block_index(self, f, path: Path, name: str, block: int, per_file: int) -> np.ndarray:
        """The (offset, nbytes) chunk index at the end of an open shard file, its crc32c checked."""
        size = f.seek(0, os.SEEK_END)
        want = 16 * per_file + CRC_BYTES
        what = f"{name} chunk index of {self.locate(block * per_file)} onwards"
        if size < want:
            raise InputError(path, f"{what}: the file has {size} bytes, fewer than its index (truncated file)")
        f.seek(size - want)
        try:
            index = np.frombuffer(unseal(f.read(want)), dtype="<u8").reshape(per_file, 2).copy()
        except ChecksumMismatch as exc:
            raise InputError(path, f"{what}: {exc}") from None
        used = index[index[:, 0] != _EMPTY]
        if used.size and int((used[:, 0] + used[:, 1]).max()) > size - want:
            raise InputError(path, f"{what}: points past the end of the file (truncated file)")
        return index

    def read(self, name: str, rows) -> np.ndarray:
        """Rows of an array by shard-level frame indices (int, slice or index array)."""
        if not is_image_array(name):
            if name not in self._low_dim:
                self._low_dim[name] = self._read_whole(name)
            return self._low_dim[name][rows]
        layout = self._fast_layout(name)
        n = self.array(name).shape[0]
        if layout is None:
            arr = self.array(name)
            if isinstance(rows, (int, np.integer, slice)):
                return np.asarray(arr[rows])
            return np.asarray(
                arr.get_orthogonal_selection((np.asarray(rows, np.int64),) + (slice(None),) * (arr.ndim - 1))
            )
        if isinstance(rows, (int, np.integer)):
            if not -n <= rows < n:
                raise IndexError(f"row {rows} out of range for {name} with {n} rows")
            return self._read_frame(name, int(rows) % n, layout)
        idx = np.arange(n)[rows] if isinstance(rows, slice) else np.asarray(rows, np.int64)
        out = np.empty((len(idx), *layout[1]), layout[2])
        for k, r in enumerate(idx):
            out[k] = self._read_frame(name, int(r), layout)
        return out

    def _read_whole(self, name: str) -> np.ndarray:
        """A whole low-dim array (see read_part)."""
        return self.read_part(name, slice(None))

    def _read_plain(self, name: str, layout: tuple[tuple[int, ...], np.dtype, int]) -> np.ndarray:
        """A whole array in ShardWriter's low-dim layout, straight from its chunk files, each chunk's crc32c checked."""
        shape, dtype, step = layout
        out = np.empty(shape, dtype)
        if out.size == 0:  # e.g. joints of a source without joints: no chunks
            return out
        buffer = np.empty((step, *shape[1:]), dtype)
        for k, start in enumerate(range(0, shape[0], step)):
            end = min(start + step, shape[0])
            chunk = self.path.joinpath(name, "c", str(k), *["0"] * (len(shape) - 1))
            try:
                numcodecs.blosc.decompress(unseal(chunk.read_bytes()), buffer)
            except FileNotFoundError:
                buffer[:] = 0  # an unwritten chunk holds the fill value, as zarr reads it
            except (ChecksumMismatch, RuntimeError, ValueError, OSError) as exc:
                raise self._chunk_error(chunk, name, start, end - 1, exc) from None
            out[start:end] = buffer[: end - start]
        return out

    def _plain_layout(self, name: str) -> tuple[tuple[int, ...], np.dtype, int] | None:
        """(shape, dtype, rows per chunk) of a low-dim array chunked along its first axis only with ShardWriter's
        codecs (bytes, blosc, crc32c), read from its zarr.json once; None for any other layout."""
        if name not in self._plain:
            self._plain[name] = self._read_plain_layout(name)
        return self._plain[name]

    def _read_plain_layout(self, name: str) -> tuple[tuple[int, ...], np.dtype, int] | None:
        try:
            meta = json.loads((self.path / name / "zarr.json").read_text())
            codecs = [c["name"] for c in meta["codecs"]]
            endian = meta["codecs"][0].get("configuration", {}).get("endian", "little")
            shape, chunks = tuple(meta["shape"]), tuple(meta["chunk_grid"]["configuration"]["chunk_shape"])
            dtype = np.dtype(meta["data_type"]).newbyteorder("<")
        except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError):
            return None
        if codecs != ["bytes", "blosc", "crc32c"] or endian != "little" or chunks[1:] != shape[1:] or not chunks[0]:
            return None
        return shape, dtype, int(chunks[0])

    def _chunk_error(self, chunk: Path, name: str, start: int, end: int, exc: Exception) -> InputError:
        """The InputError of a chunk (rows `start` to `end`) that fails its crc32c or decoding."""
        per_frame = self.array(name).shape[0] == self.meta.num_frames  # else rows are points or episodes
        rows = f"{self.locate(start)} to {self.locate(end)}" if per_frame else f"rows {start} to {end}"
        why = "crc32c checksum mismatch" if "checksum" in str(exc) else f"cannot be decoded ({exc})"
        return InputError(chunk, f"{name} chunk of {rows}: {why} (the file is corrupt)")

    def read_part(self, name: str, selection) -> np.ndarray:
        """`array(name)[selection]`, uncached (e.g. scene_sample, lang_embedding): straight from the chunk files in
        ShardWriter's low-dim layout (2 ms less per array than zarr's path: a fresh dataset's first poses or
        cameras, the scene statistics), else through zarr; a chunk failing its crc32c or decoding is an
        InputError naming the chunk file, the array and its frames."""
        layout = self._plain_layout(name)
        if layout is not None:
            return self._read_plain(name, layout)[selection]
        arr = self.array(name)
        try:
            return np.asarray(arr[selection])
        except Exception:  # noqa: BLE001 -- zarr raises ValueError, blosc RuntimeError: find the chunk to name it
            pass
        step = arr.chunks[0]
        for k, start in enumerate(range(0, arr.shape[0], step)):
            try:
                arr[start : start + step]
            except Exception as exc:  # noqa: BLE001
                end = min(start + step, arr.shape[0]) - 1
                chunk = self.path.joinpath(name, "c", str(k), *["0"] * (arr.ndim - 1))  # zarr v3's default chunk key
                raise self._chunk_error(chunk, name, start, end, exc) from None
        raise InputError(self.path / name, f"{name}: cannot be read")

    def has_checksums(self, name: str) -> bool:
        """Whether array `name`'s chunks carry a crc32c (shards written since schema 1.1)."""
        return has_chunk_checksums(self.array(name).metadata.codecs)
