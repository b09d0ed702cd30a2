"""One training sample <-> the members of a webdataset tar entry (`.npy` arrays and one `meta.json`).

A sample is the dict a random-access sampler returns (tensors, numpy arrays, str/int/float/bool
values). Every array becomes `NAME.npy` (`np.save` without pickles); the other values, the key
order and how each array was stored go into `meta.json`. Float32 arrays that are exactly
uint8 / 255, uint8 / 127.5 - 1 or float16 values (RGB in [0, 1] or [-1, 1], float16 pointmaps)
are stored in that smaller form, but only after checking that decoding gives back the very same
bits, so `decode_sample(encode_sample(x))` always equals x exactly.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

from geomola.errors import ConfigError, InputError

META = "meta.json"
NAME_RE = re.compile(r"^[a-z0-9_]+$")  # webdataset lower-cases suffixes and splits keys at dots

_DECODERS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "u8_unit": lambda u: u.astype(np.float32) / np.float32(255.0),
    "u8_sym": lambda u: u.astype(np.float32) / np.float32(127.5) - np.float32(1.0),
    "f16": lambda h: h.astype(np.float32),
}
_ENCODERS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "u8_unit": lambda x: np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8),
    "u8_sym": lambda x: np.clip(np.rint((x + 1.0) * 127.5), 0, 255).astype(np.uint8),
    "f16": lambda x: x.astype(np.float16),
}


def webdataset() -> Any:
    """The webdataset module, or a ConfigError saying how to install it (it is the optional `wds` extra)."""
    try:
        import webdataset as wds
    except ModuleNotFoundError:
        raise ConfigError("webdataset shards need the webdataset package: pip install 'geomola[wds]'") from None
    return wds


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """True when two float32 arrays are bit-identical (so NaN == NaN and -0.0 != 0.0)."""
    return a.shape == b.shape and np.array_equal(a.view(np.uint32), b.view(np.uint32))


def compact(x: np.ndarray) -> tuple[str, np.ndarray]:
    """The smallest lossless stored form of `x`: (encoding name, stored array); 'raw' when none fits."""
    if x.dtype != np.float32 or x.size == 0:
        return "raw", x
    x = np.ascontiguousarray(x)
    finite = bool(np.isfinite(x).all())
    for name in ("u8_unit", "u8_sym", "f16"):
        if name != "f16" and not finite:
            continue
        with np.errstate(invalid="ignore", over="ignore"):
            stored = _ENCODERS[name](x)
        if _same_bits(_DECODERS[name](stored), x):
            return name, stored
    return "raw", x


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def _is_plain(value: Any) -> bool:
    """JSON-safe scalar or (nested) list of them."""
    if value is None or isinstance(value, (str, bool, int, float)):
        return True
    return isinstance(value, (list, tuple)) and all(_is_plain(v) for v in value)


def encode_sample(item: Mapping[str, Any]) -> dict[str, bytes]:
    """Tar members (suffix -> bytes) of one sample; field names must be lower-case [a-z0-9_]."""
    members: dict[str, bytes] = {}
    fields: list[list[str]] = []
    values: dict[str, Any] = {}
    for name, value in item.items():
        if not NAME_RE.match(name) or name == "meta":
            raise ValueError(
                f"sample field {name!r} cannot be a tar member name (use lower-case [a-z0-9_], not 'meta')"
            )
        if isinstance(value, torch.Tensor):
            kind, array = "torch", value.detach().cpu().numpy()
        elif isinstance(value, np.ndarray):
            kind, array = "numpy", value
        elif isinstance(value, np.generic):
            kind, array = "json", None
            value = value.item()
        elif _is_plain(value):
            kind, array = "json", None
        else:
            raise TypeError(
                f"sample field {name!r}: cannot store a {type(value).__name__} (tensors, arrays, str, numbers)"
            )
        if array is None:
            values[name] = value
            fields.append([name, kind, ""])
            continue
        if array.dtype == object:
            raise TypeError(f"sample field {name!r}: object arrays would need pickles")
        enc, stored = compact(array)
        members[f"{name}.npy"] = _npy_bytes(stored)
        fields.append([name, kind, enc])
    members[META] = json.dumps({"fields": fields, "values": values}, separators=(",", ":")).encode()
    return members


def decode_sample(raw: Mapping[str, Any]) -> dict[str, Any]:
    """The sample dict back from webdataset's raw entry (suffix -> bytes, plus `__key__`, `__url__`)."""
    where = f"{raw.get('__url__', '?')}:{raw.get('__key__', '?')}"
    if META not in raw:
        raise InputError(where, f"sample has no {META} member (not written by geomola export webdataset)")
    meta = json.loads(raw[META])
    out: dict[str, Any] = {}
    for name, kind, enc in meta["fields"]:
        if kind == "json":
            out[name] = meta["values"][name]
            continue
        data = raw.get(f"{name}.npy")
        if data is None:
            raise InputError(where, f"sample lacks member {name}.npy")
        array = np.load(io.BytesIO(data), allow_pickle=False)
        if enc != "raw":
            array = _DECODERS[enc](array)
        out[name] = torch.from_numpy(array) if kind == "torch" else array
    return out
