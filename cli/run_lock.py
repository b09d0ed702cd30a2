"""The lock a training command holds on its run folder: one writer per run, on rank 0 only."""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext
from pathlib import Path

from geomola.data.locks import folder_lock
from geomola.train.distributed import is_main


def run_folder_lock(out: Path) -> AbstractContextManager:
    """Lock RUN for a training command (under torchrun only rank 0 takes it: the ranks share the run)."""
    return folder_lock(out, "training run") if is_main() else nullcontext()
