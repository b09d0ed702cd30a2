"""Numpy arrays as Arrow columns and back, and parquet reads with errors that name the file.

Fixed-shape arrays (N, *shape) are stored the way Hugging Face `datasets` stores its features
(what LeRobot's readers expect): scalars as plain columns, vectors as fixed-size lists, more
dimensions as nested lists around fixed-size rows (Array2D..Array5D).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from geomola.errors import ConfigError, InputError


def arrow():
    """(pyarrow, pyarrow.parquet, pandas), or a ConfigError naming the extra that brings them."""
    try:
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise ConfigError(
            f"LeRobot datasets need pyarrow and pandas (pip install 'geomola[ecosystem]'): {exc}"
        ) from None
    return pa, pq, pd


def arrow_column(values: np.ndarray) -> Any:
    """A pyarrow column of (N, *shape) values (see the module doc)."""
    pa, _, _ = arrow()
    values = np.ascontiguousarray(values)
    if values.ndim == 1:
        return pa.array(values)
    col = pa.FixedSizeListArray.from_arrays(
        pa.array(values.reshape(-1, values.shape[-1]).reshape(-1)), values.shape[-1]
    )
    if values.ndim == 2:
        return col
    for depth in range(values.ndim - 2, 0, -1):  # wrap the inner lists into variable lists, innermost first
        n_outer = int(np.prod(values.shape[:depth]))
        offsets = np.arange(0, n_outer * values.shape[depth] + 1, values.shape[depth], dtype=np.int32)
        col = pa.ListArray.from_arrays(pa.array(offsets), col)
    return col


def read_columns(
    path: Path, columns: list[str], episode: int | None = None, index: tuple[int, int] | None = None
) -> dict[str, list]:
    """Columns of a parquet file as Python/numpy values, rows of one episode (and `index` range)."""
    _, pq, _ = arrow()
    if not path.is_file():
        raise InputError(path, "parquet file is missing")
    try:
        names = set(pq.read_schema(path).names)
        missing = [c for c in columns if c not in names]
        if missing:
            raise InputError(path, f"lacks the columns {missing}")
        filters = []
        if episode is not None and "episode_index" in names:
            filters.append(("episode_index", "=", episode))
        if index is not None and "index" in names:
            filters += [("index", ">=", index[0]), ("index", "<", index[1])]
        table = pq.read_table(path, columns=columns, filters=filters or None)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - arrow raises many types on truncated files
        raise InputError(path, f"cannot be read as parquet ({type(exc).__name__}: {exc})") from None
    out = {}
    for name in columns:
        col = table.column(name)
        out[name] = column_values(col)
    return out


def column_values(col: Any) -> Any:
    """A (nested) list column of fixed shapes as one numpy array; ragged or struct columns as Python lists."""
    import pyarrow as pa

    col = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    shape = [len(col)]
    arr = col
    while pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        if len(arr) == 0:
            break
        lengths = (
            arr.value_lengths().to_numpy(zero_copy_only=False) if not pa.types.is_fixed_size_list(arr.type) else None
        )
        if lengths is not None and (len(set(lengths.tolist())) != 1 or arr.null_count):
            return col.to_pylist()
        shape.append(int(lengths[0]) if lengths is not None else arr.type.list_size)
        arr = arr.flatten()
    if pa.types.is_string(arr.type) or pa.types.is_struct(arr.type):
        return col.to_pylist()
    return np.array(arr.to_numpy(zero_copy_only=False)).reshape(shape)
