"""Reading a run folder's metrics.jsonl, for the trainer (resume) and for the curve plots alike."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from geomola.errors import InputError

METRICS_NAME = "metrics.jsonl"


def read_metrics_file(path: str | Path) -> list[dict[str, Any]]:
    """The records of one metrics.jsonl. A torn final line (a crash mid-write) is skipped; any other bad
    line is an InputError naming the file and the line."""
    path = Path(path)
    records: list[dict[str, Any]] = []
    lines = path.read_text(encoding="utf-8").splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise InputError(path, f"line {i + 1} is not JSON") from None
        if not isinstance(record, dict):
            raise InputError(path, f"line {i + 1} is not a JSON object")
        records.append(record)
    return records


NOT_SCALARS = ("step", "epoch", "split")


def record_scalars(record: dict[str, Any]) -> Iterator[tuple[str, str, int, float]]:
    """(split, key, step, value) of every finite numeric metric of one record; nothing without a step.

    The curve plots and the live TensorBoard mirror both read records through this, so they agree."""
    split, step = str(record.get("split", "train")), record.get("step")
    if isinstance(step, bool) or not isinstance(step, (int, float)):
        return
    for key, value in record.items():
        if key in NOT_SCALARS or isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        if math.isfinite(value):
            yield split, key, int(step), float(value)
