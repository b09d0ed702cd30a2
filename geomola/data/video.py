"""MP4 video files of RGB frames, written and read through the ffmpeg binary of `imageio-ffmpeg`.

Used by the LeRobot export and import. The default codec is lossless (libx264rgb at qp 0: RGB
without a YUV conversion), so a converted dataset survives the round trip bit for bit; `h264`
and `av1` (LeRobot's own default) are lossy and far smaller.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Literal, Self

import numpy as np

from geomola.errors import ConfigError, InputError

VideoCodec = Literal["lossless", "h264", "av1"]

# codec name, ffmpeg encoder, pixel format stored, extra encoder options
_CODECS: dict[str, tuple[str, str, str, list[str]]] = {
    "lossless": ("h264", "libx264rgb", "rgb24", ["-qp", "0", "-preset", "veryfast"]),
    "h264": ("h264", "libx264", "yuv420p", ["-crf", "18", "-preset", "veryfast"]),
    "av1": ("av1", "libsvtav1", "yuv420p", ["-crf", "30", "-preset", "8"]),
}
GOP = 2  # a key frame every 2 frames, as LeRobot writes them: cheap random access
VIDEO_BLOCK = 64  # frames decoded per ffmpeg start


def _ffmpeg():
    """The imageio_ffmpeg module, or a ConfigError naming the extra that brings it."""
    try:
        import imageio_ffmpeg
    except ImportError as exc:
        raise ConfigError(f"mp4 video needs imageio-ffmpeg (pip install 'geomola[ecosystem]'): {exc}") from None
    return imageio_ffmpeg


def codec_info(codec: str) -> tuple[str, str]:
    """(codec name, pixel format) that a video written with `codec` declares."""
    if codec not in _CODECS:
        raise ConfigError(f"unknown video codec {codec!r}; expected one of {sorted(_CODECS)}")
    name, _, pix_fmt, _ = _CODECS[codec]
    return name, pix_fmt


class Mp4Writer:
    """An mp4 file being encoded: `write(frames)` as often as needed, then `close()` (or use `with`)."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int], codec: str = "lossless"):
        codec_info(codec)
        _, encoder, pix_fmt, options = _CODECS[codec]
        h, w = self.size = size
        if pix_fmt == "yuv420p" and (h % 2 or w % 2):
            raise ConfigError(f"video codec {codec!r} needs even image sizes, got {h}x{w}: use --video lossless")
        if encoder == "libsvtav1":
            os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration at every start otherwise
        self._gen = _ffmpeg().write_frames(
            str(path),
            (w, h),
            fps=fps,
            codec=encoder,
            pix_fmt_in="rgb24",
            pix_fmt_out=pix_fmt,
            output_params=[*options, "-g", str(GOP)],
            macro_block_size=1,
            ffmpeg_log_level="error",
            quality=None,
        )
        self._gen.send(None)
        self.count = 0

    def write(self, frames: Iterable[np.ndarray]) -> None:
        """Append (H, W, 3) uint8 RGB frames."""
        for frame in frames:
            frame = np.ascontiguousarray(frame, dtype=np.uint8)
            if frame.shape != (*self.size, 3):
                raise ValueError(f"video frame {self.count} is {frame.shape}, expected {(*self.size, 3)}")
            self._gen.send(frame)
            self.count += 1

    def close(self) -> None:
        """Finish the file (ffmpeg writes the index)."""
        self._gen.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_mp4(
    path: Path, frames: Iterable[np.ndarray], fps: float, size: tuple[int, int], codec: str = "lossless"
) -> int:
    """Encode (H, W, 3) uint8 RGB frames of `size` (H, W) into `path`; returns the frame count."""
    with Mp4Writer(path, fps, size, codec) as writer:
        writer.write(frames)
    return writer.count


def read_mp4(path: Path, start: int, count: int, fps: float, size: tuple[int, int]) -> np.ndarray:
    """Frames start .. start+count-1 of `path` as (count, H, W, 3) uint8 RGB.

    Seeks half a frame before the first wanted timestamp (ffmpeg's accurate seek then drops every
    earlier frame), so timestamp rounding in the container never shifts the result by a frame.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "video file is missing")
    h, w = size
    seek = max(0.0, (start - 0.5) / fps)
    try:
        gen = _ffmpeg().read_frames(
            str(path),
            pix_fmt="rgb24",
            input_params=["-ss", f"{seek:.6f}"] if start > 0 else None,
            output_params=["-frames:v", str(count)],
        )
        meta = next(gen)
        got = [np.frombuffer(b, np.uint8) for b in gen]
    except (OSError, RuntimeError, StopIteration) as exc:
        raise InputError(path, f"cannot be decoded as video ({exc})") from None
    if tuple(meta.get("size", (w, h))) != (w, h):
        raise InputError(path, f"video frames are {meta['size'][0]}x{meta['size'][1]}, expected {w}x{h}")
    if len(got) != count:
        raise InputError(
            path, f"holds {start + len(got)} frames or fewer; frames {start}..{start + count - 1} were asked for"
        )
    return np.stack(got).reshape(count, h, w, 3)


class VideoBlocks:
    """Frames of video segments decoded VIDEO_BLOCK at a time, keeping the last block of each file.

    Starting ffmpeg costs more than decoding a few frames, so consecutive small reads share a block.
    """

    def __init__(self) -> None:
        self._last: dict[tuple[str, int], tuple[int, np.ndarray]] = {}

    def frames(
        self, path: Path, first: int, length: int, lo: int, hi: int, fps: float, size: tuple[int, int]
    ) -> np.ndarray:
        """Frames lo..hi-1 of the episode segment starting at frame `first` (of `length` frames)."""
        out = []
        for block in range(lo // VIDEO_BLOCK, (hi - 1) // VIDEO_BLOCK + 1):
            key = (str(path), first)
            start = block * VIDEO_BLOCK
            cached = self._last.get(key)
            if cached is None or cached[0] != block:
                count = min(VIDEO_BLOCK, length - start)
                cached = (block, read_mp4(path, first + start, count, fps, size))
                self._last = {k: v for k, v in self._last.items() if k[0] != key[0]}  # one block per file
                self._last[key] = cached
            a, b = max(lo, start) - start, min(hi, start + VIDEO_BLOCK) - start
            out.append(cached[1][a:b])
        return np.concatenate(out)
