"""Checks on what a webdataset export's own files claim, before anything trusts them.

An export folder may come from elsewhere (object storage, a colleague), so its index.json and
tar shards are input like any other: shard names are spliced into `pipe:` URLs (a name such as
`x.tar; rm -rf ~` would run as a shell command), and a tar's members become training tensors
(a truncated tar, a pickled object array or a wrong-shaped pointmap must not reach a model).
Each check raises an InputError naming the index file, or the tar and the sample.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from geomola.data.wds_codec import decode_sample, webdataset
from geomola.errors import InputError

SPLIT_RE = re.compile(r"[a-z0-9_]+")  # split names the export writes: train, val
SHARD_DIGITS_RE = re.compile(r"[0-9]{6,}\.tar")  # after "SPLIT-": wds_export.shard_name's %06d


def check_split_shards(index: Mapping[str, Any], split: str, where: str) -> list[tuple[str, int]]:
    """(name, samples) of every shard of `split`, refusing any name `geomola export webdataset` cannot have written.

    A name must read SPLIT-NNNNNN.tar (SPLIT lower-case [a-z0-9_]): no path separators, spaces,
    shell characters or URL schemes. `where` names the index file in the error.
    """
    if not SPLIT_RE.fullmatch(str(split)):
        raise InputError(where, f"split name {split!r} is not lower-case [a-z0-9_] (the export writes train, val)")
    entry = index["splits"][split]
    shards = entry.get("shards") if isinstance(entry, Mapping) else None
    if not isinstance(shards, list):
        raise InputError(where, f"split {split!r} has no list of shards")
    out = []
    for k, shard in enumerate(shards):
        name = shard.get("name") if isinstance(shard, Mapping) else None
        samples = shard.get("samples") if isinstance(shard, Mapping) else None
        if (
            not isinstance(name, str)
            or not name.startswith(f"{split}-")
            or not SHARD_DIGITS_RE.fullmatch(name[len(split) + 1 :])
        ):
            raise InputError(
                where,
                f"split {split!r} shard {k}: name {name!r} is not a shard name of the export "
                f"({split}-NNNNNN.tar); refused",
            )
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 0:
            raise InputError(where, f"shard {name}: sample count {samples!r} is not a non-negative integer")
        out.append((name, samples))
    return out


def check_all_shards(index: Mapping[str, Any], where: str) -> dict[str, int]:
    """Shard name -> sample count over every split of an index, each name checked as in `check_split_shards`."""
    splits = index.get("splits")
    if not isinstance(splits, Mapping):
        raise InputError(where, "has no mapping of splits")
    return {name: n for split in splits for name, n in check_split_shards(index, split, where)}


# --- sample fields ------------------------------------------------------------------------------


def field_spec(item: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """What every sample of a split holds, from one decoded sample: name -> kind (torch, numpy, json), dtype, shape.

    Samplers give equal shapes for every sample (a DataLoader stacks them), so one sample fixes them.
    """
    spec: dict[str, dict[str, Any]] = {}
    for name, value in item.items():
        if isinstance(value, torch.Tensor):
            spec[name] = {"kind": "torch", "dtype": str(value.numpy().dtype), "shape": list(value.shape)}
        elif isinstance(value, np.ndarray):
            spec[name] = {"kind": "numpy", "dtype": str(value.dtype), "shape": list(value.shape)}
        else:
            spec[name] = {"kind": "json"}
    return spec


def written_fields(tar: Path) -> dict[str, dict[str, Any]]:
    """`field_spec` of the first sample of a tar shard just written (as readers will decode it)."""
    for raw in tar_samples(str(tar)):
        return field_spec(decode_sample(raw))
    raise InputError(tar, "holds no samples")


def check_sample(item: Mapping[str, Any], spec: Mapping[str, Mapping[str, Any]], where: str) -> None:
    """InputError naming the sample (`where`) when its fields, kinds, dtypes or shapes differ from the index's `spec`."""
    missing, unknown = sorted(set(spec) - set(item)), sorted(set(item) - set(spec))
    if missing or unknown:
        raise InputError(where, f"sample fields differ from the export's index: missing {missing}, unknown {unknown}")
    for name, want in spec.items():
        value = item[name]
        if want.get("kind") == "json":
            if isinstance(value, (torch.Tensor, np.ndarray)):
                raise InputError(where, f"field {name!r} is an array, the export's index says a plain value")
            continue
        array = value.numpy() if isinstance(value, torch.Tensor) else value
        kind = "torch" if isinstance(value, torch.Tensor) else "numpy" if isinstance(value, np.ndarray) else "json"
        if kind != want.get("kind"):
            raise InputError(where, f"field {name!r} is a {kind} value, the export's index says {want.get('kind')}")
        if str(array.dtype) != want.get("dtype") or list(array.shape) != list(want.get("shape", [])):
            raise InputError(
                where,
                f"field {name!r} is {array.dtype} {list(array.shape)}, the export's index says "
                f"{want.get('dtype')} {want.get('shape')}",
            )


def decode_checked(raw: Mapping[str, Any], spec: Mapping[str, Mapping[str, Any]] | None) -> dict[str, Any]:
    """`decode_sample` with every failure (bad meta.json, unreadable or pickled .npy, unknown encoding) an
    InputError naming the tar and the sample, then checked against the index's field `spec` (None: not recorded)."""
    where = f"{raw.get('__url__', '?')}: sample {raw.get('__key__', '?')}"
    try:
        item = decode_sample(raw)
    except InputError as exc:
        raise InputError(where, exc.problem) from None
    except (ValueError, KeyError, TypeError, IndexError, EOFError, OSError, UnicodeDecodeError) as exc:
        if isinstance(exc, json.JSONDecodeError):
            problem = f"meta.json is not valid JSON ({exc})"
        elif "allow_pickle" in str(exc):
            problem = "holds an object (pickled) array; refused"
        else:
            problem = f"is not a readable sample of `geomola export webdataset` ({type(exc).__name__}: {exc})"
        raise InputError(where, problem) from None
    if spec is not None:
        check_sample(item, spec, where)
    return item


def tar_samples(url: str, expected: int | None = None) -> Iterator[dict[str, Any]]:
    """The raw samples of one tar shard; a truncated or unreadable tar, or one holding other than the `expected`
    number of samples the index gives, is an InputError naming the tar and the last good sample."""
    samples = iter(webdataset().tariterators.tarfile_samples([{"url": url}]))
    count, last = 0, None
    while True:
        try:
            raw = next(samples)
        except StopIteration:
            break
        except Exception as exc:  # noqa: BLE001 -- tarfile, zlib, OS: any failure of the stream means a broken tar
            after = "before its first sample" if last is None else f"after sample {last}"
            raise InputError(url, f"tar is truncated or corrupt {after} ({type(exc).__name__}: {exc})") from None
        count, last = count + 1, raw.get("__key__")
        yield raw
    if expected is not None and count != expected:
        raise InputError(url, f"holds {count} samples, the export's index says {expected} (truncated or replaced tar)")
