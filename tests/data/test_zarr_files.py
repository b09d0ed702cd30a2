"""zarr v3 arrays written as plain files (geomola.data.zarr_files) against zarr's own writer."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr
from zarr.codecs import BloscCodec, Crc32cCodec

from geomola.data.store import IMAGE_BLOSC, LOWDIM_BLOSC
from geomola.data.zarr_files import array_metadata, sharded_codecs, write_array, write_group, write_json


def _files(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.mark.parametrize(
    ("shape", "dtype", "rows"),
    [
        ((5000, 1, 7), "float32", 4096),
        ((12, 3), "float32", 12),
        ((9, 2), "uint8", 4),
        ((0, 7), "float32", 1),
        ((9, 0), "float32", 9),  # joints of a source without joints
    ],
)
def test_chunks_are_byte_identical_to_zarrs_and_it_reads_them(tmp_path, shape, dtype, rows):
    rng = np.random.default_rng(0)
    data = (rng.normal(size=shape) * 10).astype(dtype)
    theirs = zarr.open_group(str(tmp_path / "theirs"), mode="w", zarr_format=3)
    theirs.create_array(
        "a", data=data, chunks=(rows, *shape[1:]), compressors=(BloscCodec(**LOWDIM_BLOSC), Crc32cCodec())
    )
    write_array(tmp_path / "ours" / "a", data, rows, **LOWDIM_BLOSC)
    mine, zarrs = _files(tmp_path / "ours" / "a"), _files(tmp_path / "theirs" / "a")
    assert mine.keys() == zarrs.keys()  # the same chunk keys (the edge chunk padded as zarr pads it)
    for key in mine:
        if key.endswith("zarr.json"):
            assert json.loads(mine[key]) == json.loads(zarrs[key])
        else:
            assert mine[key] == zarrs[key], key
    back = zarr.open_array(str(tmp_path / "ours" / "a"), mode="r")
    assert back.shape == shape and np.array_equal(back[:], data)


def test_group_and_sharded_image_metadata_equal_zarrs(tmp_path):
    theirs = zarr.open_group(str(tmp_path / "theirs"), mode="w", zarr_format=3)
    theirs.attrs["geomola"] = {"episodes": [1, 2]}
    theirs.create_array(
        "cameras/front/rgb",
        shape=(40, 4, 5, 3),
        dtype="uint8",
        chunks=(1, 4, 5, 3),
        shards=(32, 4, 5, 3),
        compressors=(BloscCodec(**IMAGE_BLOSC), Crc32cCodec()),
        fill_value=0,
    )
    root = tmp_path / "ours"
    write_group(root, {"geomola": {"episodes": [1, 2]}})
    for folder in ("cameras", "cameras/front"):
        write_group(root / folder)
    codecs = sharded_codecs("uint8", (4, 5, 3), IMAGE_BLOSC)
    write_json(root / "cameras/front/rgb/zarr.json", array_metadata((40, 4, 5, 3), "uint8", (32, 4, 5, 3), codecs))
    for name in ("zarr.json", "cameras/zarr.json", "cameras/front/zarr.json", "cameras/front/rgb/zarr.json"):
        assert json.loads((root / name).read_text()) == json.loads((tmp_path / "theirs" / name).read_text()), name
    group = zarr.open_group(str(root), mode="r")
    assert group.attrs["geomola"] == {"episodes": [1, 2]} and group["cameras/front/rgb"].shards == (32, 4, 5, 3)
