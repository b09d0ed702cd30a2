"""What the store keeps of one camera frame: the resize to the stored size, and its 3D points as a
world pointmap or as depth beside the cameras (the dataset's choice, `CameraSpec.geometry`); and how
a reader of stored depth gets the world pointmap back (`DepthPointmaps`).

Both the resize and the back-projection happen here, in the converter's workers, so a source only
decodes: RGB, depth in metres (NaN where invalid) and the cameras. A pointmap is back-projected at
the frame's own resolution and then resized (nearest), so it holds the source's own points; stored
depth is resized (nearest) with the intrinsics scaled, and readers derive the pointmap from it.
"""

from __future__ import annotations

from collections import OrderedDict

import cv2
import numpy as np
import torch

from geomola.data.frames import CameraFrame
from geomola.errors import InputError
from geomola.geometry import scale_intrinsics
from geomola.geometry.backproject import camera_matrix, masked_depth
from geomola.schemas.models import CameraSpec

GEOMETRIES = ("pointmap", "depth")


def geometry_array(cam: CameraSpec) -> str | None:
    """The store's array holding camera `cam`'s 3D points (`cameras/NAME/pointmap` or `.../depth`), None: RGB only."""
    return f"cameras/{cam.name}/{cam.geometry}" if cam.has_depth else None


def geometry_shape(cam: CameraSpec) -> tuple[int, ...]:
    """Per-frame shape of that array: (H, W, 3) world xyz or (H, W) depth, both float16."""
    return (cam.height, cam.width, 3) if cam.geometry == "pointmap" else (cam.height, cam.width)


def stored_camera(cf: CameraFrame, cam: CameraSpec, source: str, index: int) -> dict[str, np.ndarray]:
    """The arrays the store writes for one camera of frame `index` ({rgb, intrinsics, extrinsics[, pointmap |
    depth]}, float32 geometry), resized to `cf.size` when the source asks; InputError naming `source` when the
    frame lacks the points its camera stores."""
    rgb, K = np.asarray(cf.rgb), np.asarray(cf.intrinsics)
    H, W = rgb.shape[:2]
    h, w = cf.size or (H, W)
    if (h, w) != (H, W):
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA if h < H else cv2.INTER_LINEAR)
        K = scale_intrinsics(np.asarray(K, np.float64), w / W, h / H)
    out = {"rgb": rgb, "intrinsics": K, "extrinsics": cf.extrinsics}
    if not cam.has_depth:
        return out
    if not cf.has_points:
        raise InputError(source, f"frame {index}: camera {cam.name!r} has no depth or pointmap")
    if cam.geometry == "depth":
        if cf.depth is None:
            raise InputError(
                source,
                f"frame {index}: camera {cam.name!r} comes as a point cloud without depth; store pointmaps (--store pointmap)",
            )
        points = masked_depth(cf.depth)  # the pixels back-projection would leave without a point
    else:
        points = cf.world_points()
    if (h, w) != (H, W):  # unresized, a mismatch is the layout check's to name
        if points.shape[:2] != (H, W):
            raise InputError(
                source, f"frame {index}: camera {cam.name!r} points are {points.shape[:2]}, its RGB {(H, W)}"
            )
        points = cv2.resize(points, (w, h), interpolation=cv2.INTER_NEAREST)
    out[cam.geometry] = points
    return out


class DepthPointmaps:
    """World pointmaps from stored depth and each frame's camera, as fast as reading a stored pointmap.

    A pixel (u, v) at depth d lies at R K^-1 (d u, d v, d) + t: the three channels (d u, d v, d) are two
    multiplies by cached column and row grids and one interleave (cv2.merge), and the camera is one
    cv2.transform by the 3 x 4 matrix [R K^-1 | t] (OpenCV's SIMD loops, where numpy's and torch's
    broadcasts over a trailing axis of 3 are two to four times slower). The intermediates live in scratch
    buffers kept per image size: fresh ones, freed at the end of each call, made glibc trim and fault the
    heap in again every frame (1.5 ms per 240 x 320 frame instead of 0.1). NaN depth gives NaN points.
    """

    def __init__(self, max_entries: int = 8):
        self.max_entries = max_entries
        self._scratch: OrderedDict[tuple[int, int], dict[str, np.ndarray]] = OrderedDict()
        self._cameras = CameraMatrices(max_entries)

    def _buffers(self, height: int, width: int) -> dict[str, np.ndarray]:
        """Column and row grids and scratch space for one image size."""
        buffers = self._scratch.get((height, width))
        if buffers is None:
            plane = (height, width)
            buffers = {
                "u": np.ascontiguousarray(np.broadcast_to(np.arange(width, dtype=np.float32), plane)),
                "v": np.ascontiguousarray(np.broadcast_to(np.arange(height, dtype=np.float32)[:, None], plane)),
                "d": np.empty(plane, np.float32),
                "du": np.empty(plane, np.float32),
                "dv": np.empty(plane, np.float32),
                "duv1": np.empty((*plane, 3), np.float32),
            }
            if len(self._scratch) >= self.max_entries:
                self._scratch.popitem(last=False)
            self._scratch[(height, width)] = buffers
        return buffers

    def __call__(self, depth: np.ndarray, K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
        """(F, H, W, 3) float32 world points of depth (F, H, W) (any float dtype) under K (F, 3, 3), c2w (F, 4, 4)."""
        frames, height, width = depth.shape
        b = self._buffers(height, width)
        d, depth_t = torch.from_numpy(b["d"]), torch.from_numpy(np.ascontiguousarray(depth))
        out = np.empty((frames, height, width, 3), np.float32)
        for f in range(frames):
            d.copy_(depth_t[f])  # any float dtype to float32
            np.multiply(b["d"], b["u"], out=b["du"])
            np.multiply(b["d"], b["v"], out=b["dv"])
            cv2.merge((b["du"], b["dv"], b["d"]), dst=b["duv1"])
            cv2.transform(b["duv1"], self._cameras(K[f], c2w[f]), dst=out[f])
        return out


class CameraMatrices:
    """camera_matrix per (K, c2w), kept for the last `max_entries` cameras (a static camera's is made once)."""

    def __init__(self, max_entries: int = 8):
        self.max_entries = max_entries
        self._cache: OrderedDict[bytes, np.ndarray] = OrderedDict()

    def __call__(self, K: np.ndarray, c2w: np.ndarray) -> np.ndarray:
        key = np.asarray(K).tobytes() + np.asarray(c2w).tobytes()
        matrix = self._cache.get(key)
        if matrix is None:
            matrix = camera_matrix(K, c2w)
            if len(self._cache) >= self.max_entries:
                self._cache.popitem(last=False)
            self._cache[key] = matrix
        return matrix


def sampled_points(depth: np.ndarray, flat: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """World points (N, 3) float32 of the pixels at row-major indices `flat` of stored depth (H, W), under the
    camera's [R K^-1 | t] (the points a reader derives there; NaN where the depth is NaN)."""
    v, u = np.divmod(flat, depth.shape[1])
    d = depth.reshape(-1)[flat].astype(np.float32)
    scaled = np.stack([d * u, d * v, d])  # (3, N)
    return (matrix[:, :3] @ scaled + matrix[:, 3:]).T
