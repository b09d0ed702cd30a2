"""Image decoding shared by the converters (resizing is the store's: geomola.data.camera_storage)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from geomola.data.stage_times import stage
from geomola.errors import InputError

cv2.setNumThreads(1)  # converters parallelise over processes; nested threads only contend


def read_image(path: str | Path, bgr: bool = False) -> np.ndarray:
    """An 8-bit image file as RGB (H, W, 3) uint8 (as OpenCV decodes it, BGR, with `bgr`); InputError when
    missing or undecodable."""
    with stage("read"):
        try:
            data = np.fromfile(path, np.uint8)
        except FileNotFoundError:
            raise InputError(path, "is missing") from None
        except OSError as exc:
            raise InputError(path, f"cannot be read ({exc.strerror or exc})") from None
    with stage("decode"):
        return decode_image_bytes(data, path, bgr)


def png_size(path: Path) -> tuple[int, int]:
    """(height, width) of a PNG from its IHDR header, without decoding; InputError when not a PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError as exc:
        raise InputError(path, f"cannot be read ({exc.strerror or exc})") from None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise InputError(path, "is not a PNG (no IHDR header)")
    return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")


def decode_image_bytes(data: np.ndarray, path: str | Path, bgr: bool = False) -> np.ndarray:
    """Decode an encoded image buffer (PNG, JPEG) to RGB uint8 (BGR with `bgr`); `path` names it in errors."""
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        raise InputError(path, "cannot be decoded (truncated or not an image)")
    return image if bgr else cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
