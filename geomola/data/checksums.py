"""crc32c checksums of the store's chunks, in zarr v3's own `crc32c` codec layout, verified on every read.

Since schema 1.1 every chunk of every array ends with the crc32c of its compressed bytes (zarr's
`Crc32cCodec` as the last bytes-to-bytes codec, so plain zarr verifies them too), and each image
shard file ends with the crc32c of its chunk index (zarr's sharding layout). A flipped byte then
fails loudly, naming the file, the array and the frame, instead of reading back as wrong pixels
or poses. Stores written before 1.1 have no chunk checksums: they still read, and `validate`
says which arrays lack them.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Any

import google_crc32c

CRC_BYTES = 4


def crc32c_bytes(data: bytes | memoryview) -> bytes:
    """The 4 little-endian bytes zarr's crc32c codec appends to `data`."""
    return struct.pack("<I", google_crc32c.value(data))


def seal(data: bytes) -> bytes:
    """`data` with its crc32c appended (what zarr's crc32c codec writes)."""
    return data + crc32c_bytes(data)


class ChecksumMismatch(ValueError):
    """Sealed bytes whose crc32c differs from the one stored with them (the caller names file, array, frame)."""


def unseal(data: bytes) -> memoryview:
    """The payload of sealed `data` after checking its crc32c; ChecksumMismatch when it differs or is missing."""
    if len(data) < CRC_BYTES:
        raise ChecksumMismatch(f"{len(data)} bytes, too short to hold a checksum (truncated file)")
    view = memoryview(data)
    payload = view[:-CRC_BYTES]
    if crc32c_bytes(payload) != view[-CRC_BYTES:]:
        raise ChecksumMismatch("crc32c checksum mismatch (the file is corrupt)")
    return payload


def has_chunk_checksums(codecs: Sequence[Any]) -> bool:
    """Whether a zarr v3 array's codec chain (or a sharding codec's inner chain) ends in crc32c per chunk."""
    if len(codecs) == 1 and hasattr(codecs[0], "codecs"):  # sharding_indexed: the inner chunks' codecs
        codecs = codecs[0].codecs
    return bool(codecs) and type(codecs[-1]).__name__ == "Crc32cCodec"
