"""What the store keeps of one camera frame: the resize to the stored size, and its 3D points as a
world pointmap or as depth beside the cameras (the dataset's choice, `CameraSpec.geometry`).

Both the resize and the back-projection happen here, in the converter's workers, so a source only
decodes: RGB, depth in metres (NaN where invalid) and the cameras. A pointmap is back-projected at
the frame's own resolution and then resized (nearest), so it holds the source's own points; stored
depth is resized (nearest) with the intrinsics scaled, and readers derive the pointmap from it.
"""

from __future__ import annotations

import cv2
import numpy as np

from geomola.data.frames import CameraFrame
from geomola.errors import InputError
from geomola.geometry import scale_intrinsics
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
        depth = np.asarray(cf.depth, np.float32)
        points = np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(np.nan))  # as back-projection reads it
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
