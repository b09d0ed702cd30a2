"""`metrics.jsonl`: one JSON object per line, flushed per line, read back tolerant of a torn last line."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from geomola.errors import ConfigError
from geomola.runs.metrics_log import METRICS_NAME, read_metrics_file, record_scalars

TENSORBOARD_DIR = "tensorboard"


def _clean(value: Any) -> Any:
    """JSON-safe value: tensors/numpy scalars to Python numbers, non-finite floats to None."""
    if hasattr(value, "item") and getattr(value, "ndim", 0) == 0:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def _metrics_path(run: str | Path) -> Path:
    """The metrics file of a run folder (or the path itself when it is a file)."""
    run = Path(run)
    return run if run.suffix == ".jsonl" else run / METRICS_NAME


def tensorboard_writer(folder: Path) -> Any:
    """A TensorBoard SummaryWriter into `folder`, or a ConfigError saying how to install tensorboard."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        raise ConfigError(
            f"--log tensorboard needs the tensorboard package ({exc}): pip install 'geomola[viz]'"
        ) from None
    return SummaryWriter(log_dir=str(folder))


class MetricsWriter:
    """Appends records to a run's metrics.jsonl; each line is written whole and flushed. With
    `tensorboard`, every numeric metric also goes to TensorBoard event files in RUN/tensorboard/,
    tagged SPLIT/KEY at the record's step (as `geomola plot --log tensorboard` writes them)."""

    def __init__(self, run: str | Path, tensorboard: bool = False):
        self.path = _metrics_path(run)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._board = tensorboard_writer(self.path.parent / TENSORBOARD_DIR) if tensorboard else None
        self._file = open(self.path, "a", encoding="utf-8")

    def write(self, record: dict[str, Any]) -> None:
        """Append one record (NaN/inf are stored as null)."""
        clean = _clean(record)
        self._file.write(json.dumps(clean, allow_nan=False) + "\n")
        self._file.flush()
        if self._board is not None:
            for split, key, step, value in record_scalars(clean):
                self._board.add_scalar(f"{split}/{key}", value, global_step=step)

    def close(self) -> None:
        """Flush to disk and close."""
        if self._board is not None:
            self._board.close()
        if not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()

    def __enter__(self) -> MetricsWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_metrics(run: str | Path) -> list[dict[str, Any]]:
    """All records of a run folder's metrics.jsonl (a torn final line from a crash is skipped)."""
    path = _metrics_path(run)
    return read_metrics_file(path) if path.is_file() else []


def truncate_metrics(run: str | Path, max_step: int) -> None:
    """Drop records with step > max_step (atomically), so a resumed run does not log steps twice."""
    path = _metrics_path(run)
    if not path.is_file():
        return
    kept = [r for r in read_metrics(path) if r.get("step", 0) <= max_step]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in kept), encoding="utf-8")
    os.replace(tmp, path)
