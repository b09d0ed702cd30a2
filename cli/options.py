"""Option parsers shared by several commands."""

from __future__ import annotations

import os
import sys
from typing import Annotated, Literal, Optional

import typer

from geomola.cli.usage import bad_value

MAX_IMAGE_SIDE = 4096  # larger sizes are typos (a converted frame would take gigabytes)


def parse_size(text: str | None, option: str = "--image-size") -> tuple[int, int] | None:
    """'256' -> (256, 256); '240x320' -> (240, 320) as (height, width); None stays None.

    A malformed size is a usage mistake of OPTION: usage line, one error line, exit 2.
    """
    if text is None:
        return None
    parts = text.lower().split("x")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        bad_value(f"{text!r} is not N or HxW, e.g. 256 or 240x320", option)
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or min(values) <= 0:
        bad_value(f"{text!r} is not N or HxW with positive integers", option)
    if max(values) > MAX_IMAGE_SIDE:
        bad_value(f"{text!r} is more than {MAX_IMAGE_SIDE} pixels a side", option)
    return values[0], values[1]


def parse_list(text: str | None) -> list[str]:
    """'front,wrist' -> ['front', 'wrist']."""
    return [p.strip() for p in (text or "").split(",") if p.strip()]


# Closed sets of option values: click refuses anything else as a usage mistake (exit 2) and --help lists them.
# tests/cli/test_usage_errors.py checks that the preset and task names match the library's registries.
OnError = Literal["fail", "skip"]
PresetName = Literal["tiny", "rlbench", "calvin", "aloha"]
Split = Literal["all", "train", "val"]
Sampler = Literal["ddpm", "ddim"]
SimTask = Literal["transfer-cube", "insertion"]


# --threads of every command that trains or samples: a count >= 1 (0 or less is a usage mistake, exit 2);
# left out, `geomola.runs.threads.default_threads()` picks one (OMP_NUM_THREADS, else the idle CPUs).
Threads = Annotated[
    Optional[int],
    typer.Option(
        "--threads",
        min=1,
        help="torch CPU threads (default: OMP_NUM_THREADS, else the CPUs this process may use less those "
        "the load average shows busy, at most the preset's max_threads; at least 1)",
        show_default=False,
    ),
]


def apply_threads(threads: int | None, most: int | None = None) -> int:
    """Run torch on --threads THREADS (None: the default, at most `most`) in this process; print the
    setting (rank 0)."""
    from geomola.cli.console import console
    from geomola.data.dist_env import is_main
    from geomola.runs.threads import set_threads

    setting = set_threads(threads, most)
    if is_main():
        console.print(setting.describe(), style="dim")
    return setting.threads


def prefer_passive_wait() -> bool:
    """Make OpenMP sleep at once when idle (OMP_WAIT_POLICY=PASSIVE) unless the user chose a policy.

    OpenMP reads the variable once, when torch is first imported, so it is set only while torch is not
    imported yet; then it holds for this process and the processes it starts. Returns whether it was set.
    The console script calls it before any command runs (no command module imports torch at import time).
    """
    if "OMP_WAIT_POLICY" in os.environ or "torch" in sys.modules:
        return False
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    return True
