"""Option parsers shared by several commands."""

from __future__ import annotations

from geomola.errors import ConfigError

MAX_IMAGE_SIDE = 4096  # larger sizes are typos (a converted frame would take gigabytes)


def parse_size(text: str | None) -> tuple[int, int] | None:
    """'256' -> (256, 256); '240x320' -> (240, 320) as (height, width); None stays None."""
    if text is None:
        return None
    parts = text.lower().split("x")
    try:
        values = [int(p) for p in parts]
    except ValueError:
        raise ConfigError(f"image size {text!r}: expected N or HxW, e.g. 256 or 240x320") from None
    if len(values) == 1:
        values = values * 2
    if len(values) != 2 or min(values) <= 0:
        raise ConfigError(f"image size {text!r}: expected N or HxW with positive integers")
    if max(values) > MAX_IMAGE_SIDE:
        raise ConfigError(f"image size {text!r}: at most {MAX_IMAGE_SIDE} pixels a side")
    return values[0], values[1]


def parse_list(text: str | None) -> list[str]:
    """'front,wrist' -> ['front', 'wrist']."""
    return [p.strip() for p in (text or "").split(",") if p.strip()]
