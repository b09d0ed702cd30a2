"""Tampered webdataset tars: every one gives an InputError naming the tar and the sample, never a raw traceback
or a sample of another shape than the export's index records.

Kind of each case (issue 13): truncated tars, bad meta.json, pickled or unreadable .npy members
were "traceback"; a tar cut at a member boundary and members of other shapes or dtypes were
"silent wrong result" (fewer samples, or wrong tensors handed to the model).
"""

from __future__ import annotations

import io
import json
import re
import tarfile
from pathlib import Path

import numpy as np
import pytest

from geomola.data.wds_input import ShardSamples
from geomola.errors import InputError

pytest.importorskip("webdataset")

SHARD = "train-000000.tar"


def members(tar: Path) -> dict[str, bytes]:
    """Every member of a tar, in order."""
    with tarfile.open(tar) as t:
        return {m.name: t.extractfile(m).read() for m in t.getmembers()}


def write_members(tar: Path, content: dict[str, bytes]) -> None:
    """Rewrite `tar` with exactly these members, in order."""
    with tarfile.open(tar, "w") as t:
        for name, data in content.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            t.addfile(info, io.BytesIO(data))


def first_key(content: dict[str, bytes]) -> str:
    return next(iter(content)).split(".")[0]


def npy(array: np.ndarray, allow_pickle: bool = False) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=allow_pickle)
    return buf.getvalue()


def read_all(export: Path) -> list[dict]:
    return list(ShardSamples(str(export), resample=False, shuffle_buffer=0))


def expect_error(export: Path, pattern: str) -> None:
    """Reading the export fails with an InputError whose message names the tampered tar and matches `pattern`."""
    with pytest.raises(InputError, match=re.escape(str(export / SHARD)) + pattern):
        read_all(export)


def tamper(export: Path, edit) -> str:
    """Apply `edit(members, key)` to the first sample of the first train shard; returns that sample's key."""
    content = members(export / SHARD)
    key = first_key(content)
    edit(content, key)
    write_members(export / SHARD, content)
    return key


@pytest.mark.parametrize("keep", [0.05, 0.3, 0.5, 0.8, 0.95])
def test_truncated_tar(export_copy, keep):
    """Traceback: tarfile's ReadError came out raw (or a partial last sample as a KeyError)."""
    tar = export_copy / SHARD
    tar.write_bytes(tar.read_bytes()[: int(tar.stat().st_size * keep)])
    expect_error(
        export_copy,
        r": (tar is truncated or corrupt (after sample \d{9}|before its first sample)"
        r"|sample \d{9}: sample (has no meta.json|lacks member)|holds \d samples, the export's)",
    )


def test_tar_cut_at_a_member_boundary_has_fewer_samples_than_the_index(export_copy):
    """Silent wrong result: a tar missing its last sample read as a shorter, valid shard."""
    content = members(export_copy / SHARD)
    last = list(content)[-1].split(".")[0]
    write_members(export_copy / SHARD, {k: v for k, v in content.items() if not k.startswith(last + ".")})
    expect_error(export_copy, r": holds 3 samples, the export's index says 4")


def test_garbage_tar_before_its_first_sample(export_copy):
    """Traceback: a tar of random bytes."""
    (export_copy / SHARD).write_bytes(np.random.default_rng(0).bytes(4096))
    expect_error(export_copy, r": tar is truncated or corrupt before its first sample")


def test_meta_json_that_is_not_json(export_copy):
    """Traceback: json.JSONDecodeError without the sample."""
    key = tamper(export_copy, lambda c, k: c.__setitem__(f"{k}.meta.json", b"{not json"))
    expect_error(export_copy, rf": sample {key}: meta.json is not valid JSON")


@pytest.mark.parametrize(
    "meta",
    [
        {"fields": 3, "values": {}},
        {"fields": [["rgb_past", "numpy", "rot13"]], "values": {}},
        ["fields"],
        {"fields": [["x", "json", ""]], "values": {}},
    ],
)
def test_meta_json_of_another_shape(export_copy, meta):
    """Traceback: TypeError / KeyError from a meta.json with other fields, encodings or values."""
    key = tamper(export_copy, lambda c, k: c.__setitem__(f"{k}.meta.json", json.dumps(meta).encode()))
    expect_error(export_copy, rf": sample {key}: (is not a readable sample|sample lacks)")


def test_object_array_member_is_refused(export_copy):
    """Traceback: numpy's "Object arrays cannot be loaded when allow_pickle=False" without the sample."""

    def edit(c, k):
        name = next(n for n in c if n.startswith(k) and n.endswith(".npy"))
        c[name] = npy(np.array([{"a": 1}], dtype=object), allow_pickle=True)

    key = tamper(export_copy, edit)
    expect_error(export_copy, rf": sample {key}: holds an object \(pickled\) array; refused")


def test_unreadable_npy_member(export_copy):
    """Traceback: a .npy member of random bytes."""

    def edit(c, k):
        name = next(n for n in c if n.startswith(k) and n.endswith(".npy"))
        c[name] = b"\x93NUMPY garbage"

    key = tamper(export_copy, edit)
    expect_error(export_copy, rf": sample {key}: is not a readable sample")


def test_missing_npy_member(export_copy):
    """Traceback before: the error named the sample but not in the tar's terms; now tar and sample."""

    def edit(c, k):
        del c[next(n for n in c if n.startswith(k) and n.endswith(".npy"))]

    key = tamper(export_copy, edit)
    expect_error(export_copy, rf": sample {key}: sample lacks member")


def raw_fields(content: dict[str, bytes], key: str) -> list[list[str]]:
    return json.loads(content[f"{key}.meta.json"])["fields"]


def test_member_of_another_shape_is_refused(export_copy):
    """Silent wrong result: a member of another shape decoded and went to the model."""

    def edit(c, k):
        name, _, enc = next(f for f in raw_fields(c, k) if f[1] != "json")
        stored = np.load(io.BytesIO(c[f"{k}.{name}.npy"]))
        c[f"{k}.{name}.npy"] = npy(np.concatenate([stored, stored]))

    key = tamper(export_copy, edit)
    expect_error(export_copy, rf": sample {key}: field '\w+' is float32 \[.*\], the export's index says float32 \[")
    pattern = f"pipe:cat {export_copy}/train-{{000000..000001}}.tar"  # shards named by a pattern: same check
    with pytest.raises(InputError, match=rf"pipe:cat {re.escape(str(export_copy / SHARD))}: sample {key}: field"):
        list(ShardSamples(pattern, resample=False, shuffle_buffer=0))


def test_member_of_another_dtype_is_refused(export_copy):
    """Silent wrong result: a float64 member where the export wrote float32."""

    def edit(c, k):
        fields = raw_fields(c, k)
        i = next(i for i, f in enumerate(fields) if f[1] != "json")
        name = fields[i][0]
        stored = np.load(io.BytesIO(c[f"{k}.{name}.npy"]))
        c[f"{k}.{name}.npy"] = npy(stored.astype(np.float64))
        fields[i][2] = "raw"
        meta = json.loads(c[f"{k}.meta.json"])
        meta["fields"] = fields
        c[f"{k}.meta.json"] = json.dumps(meta).encode()

    key = tamper(export_copy, edit)
    expect_error(export_copy, rf": sample {key}: field '\w+' is float64 ")


def test_extra_field_is_refused(export_copy):
    """Silent wrong result: a sample with a field the export never wrote."""

    def edit(c, k):
        meta = json.loads(c[f"{k}.meta.json"])
        meta["fields"].append(["sneaky", "json", ""])
        meta["values"]["sneaky"] = 1
        c[f"{k}.meta.json"] = json.dumps(meta).encode()

    key = tamper(export_copy, edit)
    expect_error(
        export_copy,
        rf": sample {key}: sample fields differ from the export's index: missing \[\], unknown \['sneaky'\]",
    )


def test_index_records_every_fields_dtype_and_shape(small_export):
    """The export writes the spec readers check against; the untampered export reads back whole."""
    index = json.loads((small_export / "index.json").read_text())
    fields = index["splits"]["train"]["fields"]
    sample = read_all(small_export)[0]
    assert set(fields) == set(sample)
    for name, spec in fields.items():
        if spec["kind"] != "json":
            value = sample[name].numpy() if spec["kind"] == "torch" else sample[name]
            assert (str(value.dtype), list(value.shape)) == (spec["dtype"], spec["shape"])
