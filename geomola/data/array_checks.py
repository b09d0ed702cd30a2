"""Read every frame of every array of a dataset once: each corrupt chunk found, and arrays without checksums.

`geomola validate` runs this before its content checks: reading decodes every chunk and checks its
crc32c (geomola.data.checksums), so a flipped byte in any array, RGB included, is reported with
the file, the array and the frame instead of crashing validate or reading back as wrong values.
"""

from __future__ import annotations

import zarr

from geomola.data.dataset import Dataset
from geomola.data.store import ShardReader, is_image_array
from geomola.errors import InputError

MAX_REPORTED = 5  # bad frames listed per array; the rest are counted


def shard_arrays(reader: ShardReader) -> list[str]:
    """Every array of a shard (nested names such as 'cameras/front/rgb'), sorted."""
    return sorted(path for path, node in reader.group.members(max_depth=None) if isinstance(node, zarr.Array))


def unreadable_frames(reader: ShardReader, name: str) -> list[tuple[str, str]]:
    """(file, problem) per bad frame (image arrays) or per array (others), the problem naming array and frame."""
    if not is_image_array(name):
        try:
            reader.read(name, slice(None))
        except InputError as exc:
            return [(str(exc.path), exc.problem)]
        return []
    bad = []
    for row in range(reader.array(name).shape[0]):
        try:
            reader.read(name, row)
        except InputError as exc:
            if (str(exc.path), exc.problem) not in bad[-1:]:  # a bad chunk index: once for its whole block
                bad.append((str(exc.path), exc.problem))
    if len(bad) > MAX_REPORTED:
        bad = bad[:MAX_REPORTED] + [
            (str(reader.path / name), f"{name}: {len(bad) - MAX_REPORTED} more corrupt frame(s)")
        ]
    return bad


def corrupt_arrays(ds: Dataset) -> tuple[list[tuple[str, str]], set[tuple[int, str]]]:
    """((file, problem) list, {(shard, array)}) of every chunk of the dataset that does not read back."""
    found, bad = [], set()
    for i in range(len(ds.manifest.shards)):
        reader = ds.shard(i)
        for name in shard_arrays(reader):
            problems = unreadable_frames(reader, name)
            if problems:
                found += problems
                bad.add((i, name))
    return found, bad


def checksum_note(ds: Dataset) -> str | None:
    """A sentence when arrays of the dataset carry no chunk crc32c (written before schema 1.1), else None."""
    arrays = [(i, name) for i in range(len(ds.manifest.shards)) for name in shard_arrays(ds.shard(i))]
    absent = [f"{ds.manifest.shards[i].path}/{name}" for i, name in arrays if not ds.shard(i).has_checksums(name)]
    if not absent:
        return None
    return (
        f"{len(absent)} of {len(arrays)} arrays have no chunk checksums (schema {ds.manifest.schema_version}, "
        f"before 1.1; e.g. {absent[0]}): a flipped byte in them is found only where it breaks decoding; "
        "convert again to add them"
    )
