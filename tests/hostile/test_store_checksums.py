"""Flipped, truncated and corrupt bytes in a converted store are seen: on read (cheaply) and by `validate`
(every array, RGB included), each error naming the file, the array and the frame.

Kind of each case (issue 13): a flipped byte in a chunk or a shard index read back as wrong
pixels or poses, or validate said "ok" ("silent wrong result"); a corrupt pointmap chunk made
validate crash ("traceback"). Stores written before schema 1.1 (no chunk checksums) still read.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import zarr
from typer.testing import CliRunner
from zarr.codecs import BloscCodec

import geomola
from geomola.cli.app import app
from geomola.data.store import BLOCK_FRAMES, LOWDIM_BLOSC
from geomola.data.validate import checksum_note, validate_dataset
from geomola.errors import InputError

SHARD = "shards/shard-00000.zarr"
ROW, EPISODE, FRAME = 11, 1, 3  # shard 0 holds episodes 0 and 1 of 8 frames: row 11 is episode 1 frame 3


def block_file(root: Path, name: str) -> Path:
    return root / SHARD / name / "c" / "0" / "0" / "0" / "0"


def chunk_span(path: Path, row: int) -> tuple[int, int]:
    """(offset, nbytes) of inner chunk `row` of a shard file, from its index."""
    data = path.read_bytes()
    index = np.frombuffer(data[-(16 * BLOCK_FRAMES + 4) : -4], "<u8").reshape(BLOCK_FRAMES, 2)
    return int(index[row, 0]), int(index[row, 1])


def flip(path: Path, at: int, n: int = 1) -> None:
    data = bytearray(path.read_bytes())
    for i in range(at, at + n):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def flip_frame(root: Path, name: str, row: int = ROW) -> Path:
    """Flip one byte in the middle of frame `row`'s compressed chunk of image array `name`."""
    path = block_file(root, name)
    offset, nbytes = chunk_span(path, row)
    flip(path, offset + nbytes // 2)
    return path


def problems_of(root: Path) -> list[str]:
    return [str(p) for p in validate_dataset(root)]


@pytest.mark.parametrize(
    "name", ["cameras/front/rgb", "cameras/wrist/rgb", "cameras/front/pointmap", "cameras/wrist/pointmap"]
)
def test_flipped_byte_in_an_image_frame(dataset_copy, name):
    """Silent wrong result: the frame decoded to other pixels / points, and validate said ok (it never read RGB)."""
    path = flip_frame(dataset_copy, name)
    message = rf"{path}: {name} episode {EPISODE} frame {FRAME} \(shard row {ROW}\): crc32c checksum mismatch"
    problems = problems_of(dataset_copy)
    assert len(problems) == 1 and re.match(message, problems[0]), problems
    cam, field = name.split("/")[1:]
    ep = geomola.open_dataset(dataset_copy).episode(EPISODE)
    with pytest.raises(InputError, match=message):  # the read itself refuses it
        ep.get(f"{cam}/{field}", FRAME)
    ep.get(f"{cam}/{field}", FRAME + 1)  # the other frames still read


@pytest.mark.parametrize(
    "name",
    [
        "ee_pose",
        "joints",
        "gripper",
        "gripper_raw",
        "cameras/front/extrinsics",
        "cameras/wrist/intrinsics",
        "scene_sample",
    ],
)
def test_flipped_byte_in_a_low_dim_chunk(dataset_copy, name):
    """Silent wrong result: a flipped byte in a pose chunk gave other poses (or a blosc error without the file)."""
    chunk = dataset_copy / SHARD / name / "c" / "0"
    path = chunk if chunk.is_file() else next(p for p in sorted(chunk.rglob("*")) if p.is_file())
    flip(path, path.stat().st_size // 2)
    rows = "rows 0 to " if name == "scene_sample" else "episode 0 frame 0 (shard row 0) to "  # points, not frames
    problems = problems_of(dataset_copy)
    assert len(problems) == 1 and problems[0].startswith(f"{path}: {name} chunk of {rows}"), problems
    assert problems[0].endswith("crc32c checksum mismatch (the file is corrupt)")
    reader = geomola.open_dataset(dataset_copy).shard(0)
    with pytest.raises(InputError, match="crc32c checksum mismatch"):  # the read itself refuses it
        reader.read_part(name, slice(None)) if name == "scene_sample" else reader.read(name, slice(None))


def test_flipped_byte_in_a_shard_index(dataset_copy):
    """Silent wrong result / traceback: a corrupt index pointed the reader at other bytes."""
    path = block_file(dataset_copy, "cameras/front/rgb")
    flip(path, path.stat().st_size - 4 - 16 * BLOCK_FRAMES + 16 * ROW)  # the offset of row ROW
    message = (
        rf"{path}: cameras/front/rgb chunk index of episode 0 frame 0 \(shard row 0\) onwards: crc32c checksum mismatch"
    )
    with pytest.raises(InputError, match=message):
        geomola.open_dataset(dataset_copy).episode(0).rgb("front", 0)
    problems = problems_of(dataset_copy)
    assert len(problems) == 1 and "chunk index" in problems[0], problems


def test_truncated_image_shard_file(dataset_copy):
    """Traceback: a shard file cut short (a copy interrupted) raised OSError / blosc errors."""
    path = block_file(dataset_copy, "cameras/wrist/pointmap")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    with pytest.raises(
        InputError,
        match=rf"{path}: cameras/wrist/pointmap chunk index of episode 0 frame 0 "
        r"\(shard row 0\) onwards: crc32c checksum mismatch",
    ):
        geomola.open_dataset(dataset_copy).episode(0).pointmap("wrist")
    path.write_bytes(path.read_bytes()[:100])  # shorter than the index itself
    with pytest.raises(
        InputError,
        match=rf"{path}: cameras/wrist/pointmap chunk index .*: the file has 100 bytes, "
        "fewer than its index \\(truncated file\\)",
    ):
        geomola.open_dataset(dataset_copy).episode(0).pointmap("wrist")
    assert len(problems_of(dataset_copy)) == 1


def test_garbage_pointmap_chunk_does_not_crash_validate(dataset_copy):
    """Traceback: a pointmap chunk of garbage made `geomola validate` crash in blosc; now one problem line, exit 1."""
    path = block_file(dataset_copy, "cameras/front/pointmap")
    offset, nbytes = chunk_span(path, ROW)
    flip(path, offset, nbytes)  # every byte of the chunk, blosc header included
    r = CliRunner().invoke(app, ["validate", str(dataset_copy)])
    assert r.exit_code == 1 and (r.exception is None or isinstance(r.exception, SystemExit)), r.output
    assert f"episode {EPISODE} frame {FRAME}" in r.output and "1 problem(s)" in r.output


def test_sound_store_has_checksums_everywhere_and_validates(small_dataset):
    ds = geomola.open_dataset(small_dataset)
    reader = ds.shard(0)
    names = [p for p, node in reader.group.members(max_depth=None) if isinstance(node, zarr.Array)]
    assert len(names) == 13 and all(reader.has_checksums(n) for n in names)
    assert ds.manifest.schema_version == "1.2" and validate_dataset(small_dataset) == []
    assert checksum_note(small_dataset) is None


def test_plain_zarr_checks_the_same_checksums(dataset_copy):
    """The store stays plain zarr v3: zarr reads it, and refuses the flipped byte on its own."""
    ds = geomola.open_dataset(dataset_copy)
    want = ds.episode(EPISODE).rgb("front", FRAME)
    arr = zarr.open_array(str(dataset_copy / SHARD / "cameras/front/rgb"), mode="r")
    assert np.array_equal(arr[ROW], want)
    flip_frame(dataset_copy, "cameras/front/rgb")
    with pytest.raises(ValueError, match="checksum"):
        zarr.open_array(str(dataset_copy / SHARD / "cameras/front/rgb"), mode="r")[ROW]


# --- stores written before schema 1.1 --------------------------------------------------------------


def downgrade_to_schema_1_0(root: Path) -> None:
    """Rewrite a store as schema 1.0 wrote it: no crc32c on any chunk (shard-file indexes keep theirs)."""
    from geomola.data.checksums import seal

    for shard in sorted((root / "shards").glob("*.zarr")):
        group = zarr.open_group(str(shard), mode="a", zarr_format=3)
        for name, node in list(group.members(max_depth=None)):
            if not isinstance(node, zarr.Array):
                continue
            if name.endswith(("/rgb", "/pointmap")):
                meta_path = shard / name / "zarr.json"
                meta = json.loads(meta_path.read_text())
                inner = meta["codecs"][0]["configuration"]["codecs"]
                assert inner[-1]["name"] == "crc32c"
                meta["codecs"][0]["configuration"]["codecs"] = inner[:-1]
                meta_path.write_text(json.dumps(meta))
                for f in (shard / name / "c").rglob("*"):
                    if f.is_file():
                        data = f.read_bytes()
                        index = np.frombuffer(data[-(16 * BLOCK_FRAMES + 4) : -4], "<u8").reshape(-1, 2).copy()
                        chunks = [data[o : o + n - 4] for o, n in index if o != np.iinfo(np.uint64).max]
                        offsets = np.cumsum([0] + [len(c) for c in chunks])
                        for i, c in enumerate(chunks):
                            index[i] = (offsets[i], len(c))
                        f.write_bytes(b"".join(chunks) + seal(index.tobytes()))
            else:
                data, chunks = node[:], node.chunks
                del group[name]
                group.create_array(name, data=data, chunks=chunks, compressors=BloscCodec(**LOWDIM_BLOSC))
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["schema_version"] = "1.0"
    (root / "manifest.json").write_text(json.dumps(manifest))


@pytest.fixture
def old_store(dataset_copy) -> Path:
    downgrade_to_schema_1_0(dataset_copy)
    return dataset_copy


def test_store_without_checksums_reads_the_same_and_validate_says_so(old_store, small_dataset):
    new, old = geomola.open_dataset(small_dataset), geomola.open_dataset(old_store)
    for e in range(len(new)):
        for name in ("front/rgb", "wrist/pointmap", "ee_pose", "joints"):
            assert np.array_equal(new.episode(e).get(name), old.episode(e).get(name), equal_nan=True)
    assert not old.shard(0).has_checksums("cameras/front/rgb")
    assert validate_dataset(old_store) == []
    assert checksum_note(old_store).startswith("26 of 26 arrays have no chunk checksums (schema 1.0, before 1.1")
    r = CliRunner().invoke(app, ["validate", str(old_store)])
    assert r.exit_code == 0 and "no chunk checksums" in r.output and "ok" in r.output


def test_corrupt_pointmap_in_a_store_without_checksums_does_not_crash_validate(old_store):
    """Traceback: blosc's RuntimeError came out of validate; now a problem naming file, array and frame."""
    path = block_file(old_store, "cameras/front/pointmap")
    offset, nbytes = chunk_span(path, ROW)
    flip(path, offset, 16)  # the blosc header of the chunk
    problems = problems_of(old_store)
    assert any(
        p.startswith(
            f"{path}: cameras/front/pointmap episode {EPISODE} frame {FRAME} (shard row {ROW}): cannot be decompressed"
        )
        for p in problems
    ), problems
