"""Option parsers shared by several commands."""

from __future__ import annotations

from typing import Literal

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
