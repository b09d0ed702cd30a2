"""Hostile index.json: shard names and counts an export cannot have written are refused before any shard is opened.

Kind of each case (issue 13): a shell command in a name is "code executed"; the other names and
counts were "silent wrong result" (a file outside the export read as a shard) or "traceback".
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from geomola.data.wds_input import ShardSamples
from geomola.data.wds_meta import open_training_data
from geomola.errors import InputError

pytest.importorskip("webdataset")


def tamper_index(export: Path, edit) -> Path:
    """Apply `edit(index)` to the export's index.json in place; returns the index path."""
    path = export / "index.json"
    index = json.loads(path.read_text())
    edit(index)
    path.write_text(json.dumps(index))
    return path


def rename_first_train_shard(name):
    def edit(index):
        index["splits"]["train"]["shards"][0]["name"] = name

    return edit


def read_all(data: str, split: str = "train") -> int:
    """Open the export as a trainer would and read one epoch."""
    return sum(1 for _ in ShardSamples(data, split, resample=False, shuffle_buffer=0))


@pytest.mark.parametrize("how", ["pipe_index", "folder", "pipe_pattern"])
def test_shell_command_in_shard_name_runs_nothing(export_copy, tmp_path, how):
    """Code executed: `x.tar; touch P` spliced into `pipe:cat DIR/x.tar; touch P -` ran touch."""
    planted = tmp_path / "P"
    index = tamper_index(export_copy, rename_first_train_shard(f"x.tar; touch {planted}"))
    data = {
        "pipe_index": f"pipe:cat {index}",
        "folder": str(export_copy),
        "pipe_pattern": f"pipe:cat {export_copy}/train-{{000000..000001}}.tar",
    }[how]
    with pytest.raises(InputError, match=r"index\.json: split 'train' shard 0: name 'x\.tar; touch .*refused"):
        read_all(data)
    assert not planted.exists()


@pytest.mark.parametrize(
    "name",
    [
        "../train-000000.tar",
        "/etc/passwd",
        "pipe:touch P",
        "train-000000.tar -",
        "train-0.tar",
        "val-000000.tar",
        "train-000000.tar\n",
        "train-00000a.tar",
        7,
    ],
)
def test_shard_name_outside_the_export_pattern_is_refused(export_copy, name):
    """Silent wrong result: a name with a path or another split's prefix read a file that is not this split's shard."""
    index = tamper_index(export_copy, rename_first_train_shard(name))
    with pytest.raises(InputError, match=rf"{index}: split 'train' shard 0: name .* is not a shard name"):
        read_all(str(export_copy))


def test_split_name_with_shell_characters_is_refused(export_copy):
    """Code executed (through the split's shard names): split names must be lower-case [a-z0-9_]."""

    def edit(index):
        index["splits"]["x;id"] = index["splits"].pop("val")

    index = tamper_index(export_copy, edit)
    with pytest.raises(InputError, match=rf"{index}: split name 'x;id' is not lower-case"):
        read_all(str(export_copy), "x;id")
    pattern = f"{export_copy}/train-{{000000..000001}}.tar"  # the index beside a pattern is checked whole
    with pytest.raises(InputError, match="split name 'x;id'"):
        read_all(pattern)


@pytest.mark.parametrize("samples", [-1, "4", 2.5, None, True])
def test_sample_count_that_is_not_a_count_is_refused(export_copy, samples):
    """Traceback / silent wrong result: a count of "4" or -1 came out as a TypeError or a wrong epoch length."""

    def edit(index):
        index["splits"]["train"]["shards"][0]["samples"] = samples

    index = tamper_index(export_copy, edit)
    with pytest.raises(InputError, match=rf"{index}: shard train-000000.tar: sample count .* is not a non-negative"):
        open_training_data(str(export_copy), "pretrain")


def test_splits_that_are_not_a_mapping_are_refused(export_copy):
    """Traceback: `splits` as a list raised a raw TypeError."""

    def edit(index):
        index["splits"] = [index["splits"]["train"]]

    index = tamper_index(export_copy, edit)
    with pytest.raises(InputError, match=rf"{index}: is not an index.json"):
        read_all(f"pipe:cat {index}")


def test_untampered_export_still_reads(small_export):
    """The checks refuse nothing the export writes: every sample of both splits reads back."""
    index = json.loads((small_export / "index.json").read_text())
    assert read_all(str(small_export)) == index["splits"]["train"]["samples"] > 0
    assert read_all(f"pipe:cat {small_export}/index.json", "val") == index["splits"]["val"]["samples"] > 0
