"""zarr v3 groups and arrays written as plain files: the `zarr.json` documents zarr itself writes and
chunks compressed by numcodecs' Blosc with their crc32c, without zarr's asynchronous I/O.

A shard holds a dozen small arrays; creating them through zarr cost 60-120 ms per shard (its event
loop thread, per-array store round trips), a tenth of converting a 300-frame episode
(`benchmarks/convert.py`). Plain `zarr.open_group` reads what these functions write, and the chunk
files are byte-identical to zarr's (tests/data/test_zarr_files.py).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numcodecs
import numpy as np

from geomola.data.checksums import seal

_SHUFFLES = {
    "noshuffle": numcodecs.Blosc.NOSHUFFLE,
    "shuffle": numcodecs.Blosc.SHUFFLE,
    "bitshuffle": numcodecs.Blosc.BITSHUFFLE,
}
_LITTLE = {"name": "bytes", "configuration": {"endian": "little"}}
_CRC = {"name": "crc32c"}


def bytes_codec(dtype: np.dtype) -> dict:
    """The `bytes` entry: little-endian, with no endianness for one-byte types (as zarr writes it)."""
    return {"name": "bytes"} if np.dtype(dtype).itemsize == 1 else _LITTLE


def blosc_codec(dtype: np.dtype, cname: str, clevel: int, shuffle: str) -> dict:
    """The `blosc` entry of a codec chain, as zarr's BloscCodec writes it for `dtype`."""
    config = {
        "typesize": int(np.dtype(dtype).itemsize),
        "cname": cname,
        "clevel": clevel,
        "shuffle": shuffle,
        "blocksize": 0,
    }
    return {"name": "blosc", "configuration": config}


def array_metadata(shape: tuple[int, ...], dtype: str, chunks: tuple[int, ...], codecs: list[dict]) -> dict:
    """A zarr v3 array's `zarr.json` document (regular chunk grid, default '/' chunk keys, fill value 0)."""
    kind = np.dtype(dtype).kind
    return {
        "shape": [int(s) for s in shape],
        "data_type": str(np.dtype(dtype)),
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [int(c) for c in chunks]}},
        "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
        "fill_value": 0.0 if kind == "f" else 0,
        "codecs": codecs,
        "attributes": {},
        "zarr_format": 3,
        "node_type": "array",
        "storage_transformers": [],
    }


def sharded_codecs(dtype: str, frame_shape: tuple[int, ...], blosc: dict) -> list[dict]:
    """The codec chain of an image array stored one inner chunk per frame in `sharding_indexed` shard files."""
    inner = [bytes_codec(dtype), blosc_codec(np.dtype(dtype), **blosc), _CRC]
    config = {
        "chunk_shape": [1, *frame_shape],
        "codecs": inner,
        "index_codecs": [_LITTLE, _CRC],
        "index_location": "end",
    }
    return [{"name": "sharding_indexed", "configuration": config}]


def write_json(path: Path, document: dict) -> None:
    """Write a `zarr.json` (creating its folder)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(document, indent=2, allow_nan=False))


def write_group(folder: Path, attributes: dict | None = None) -> None:
    """A zarr v3 group's `zarr.json`."""
    write_json(folder / "zarr.json", {"attributes": attributes or {}, "zarr_format": 3, "node_type": "group"})


def write_groups_above(root: Path, name: str) -> None:
    """The group documents of every folder between `root` and array `name` (e.g. cameras/, cameras/front/)."""
    parts = name.split("/")[:-1]
    for i in range(1, len(parts) + 1):
        folder = root.joinpath(*parts[:i])
        if not (folder / "zarr.json").exists():
            write_group(folder)


def write_array(folder: Path, data: np.ndarray, chunk_rows: int, cname: str, clevel: int, shuffle: str) -> None:
    """A whole array chunked along its first axis only (`chunk_rows` rows per chunk, the last chunk padded
    with zeros to full size as zarr stores edge chunks), each chunk blosc-compressed and sealed."""
    data = np.ascontiguousarray(data)
    chunk_rows = max(1, int(chunk_rows))
    chunks = (chunk_rows, *data.shape[1:])
    codecs = [bytes_codec(data.dtype), blosc_codec(data.dtype, cname, clevel, shuffle), _CRC]
    write_json(folder / "zarr.json", array_metadata(data.shape, str(data.dtype), chunks, codecs))
    codec = numcodecs.Blosc(cname=cname, clevel=clevel, shuffle=_SHUFFLES[shuffle], blocksize=0)
    tail = ["0"] * (data.ndim - 1)
    for k in range(math.ceil(data.shape[0] / chunk_rows) if data.size else 0):  # no bytes, no chunks (as zarr)
        chunk = data[k * chunk_rows : (k + 1) * chunk_rows]
        if len(chunk) < chunk_rows:
            chunk = np.concatenate([chunk, np.zeros((chunk_rows - len(chunk), *data.shape[1:]), data.dtype)])
        path = folder.joinpath("c", str(k), *tail)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(seal(codec.encode(chunk.astype(chunk.dtype.newbyteorder("<"), copy=False))))
