"""The calibration file of ALOHA recordings: per camera pinhole intrinsics and camera-to-world pose.

Stock ALOHA files carry no camera model, so a converter needs one from the user; the sim
recorder writes one derived from the MuJoCo camera. Conventions (the toolkit's): OpenCV camera
(x right, y down, z forward, positive focal lengths), integer pixel indices used directly as
coordinates (pixel (u, v) = column u, row v), `c2w` a 4x4 rigid camera-to-world transform in
metres, in the frame named by `world_frame`. `depth_scale` is metres per stored depth unit
(1.0 or absent: depth is stored in metres; 0.001: millimetres).

Example::

    {"world_frame": "mujoco_world",
     "cameras": {"top": {"fx": 148.19, "fy": 148.19, "cx": 159.5, "cy": 119.5,
                         "width": 320, "height": 240, "depth_scale": 1.0,
                         "c2w": [[1, 0, 0, 0], [0, -1, 0, 0.6], [0, 0, -1, 0.8], [0, 0, 0, 1]]}}}
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from geomola.errors import InputError


class CameraCalibration(BaseModel):
    """One camera: OpenCV pinhole intrinsics at the stored image size and its camera-to-world pose."""

    model_config = ConfigDict(extra="forbid")

    fx: float = Field(gt=0, description="focal length along x (columns), pixels")
    fy: float = Field(gt=0, description="focal length along y (rows), pixels")
    cx: float = Field(description="principal point column, pixels (integer indices as coordinates)")
    cy: float = Field(description="principal point row, pixels")
    width: int = Field(gt=0, description="image width in pixels the intrinsics refer to")
    height: int = Field(gt=0, description="image height in pixels")
    c2w: list[list[float]] = Field(description="4x4 camera-to-world, OpenCV camera axes, metres")
    depth_scale: float | None = Field(
        default=None, gt=0, description="metres per stored depth unit; absent or 1.0 = metres"
    )

    @field_validator("c2w")
    @classmethod
    def _rigid_4x4(cls, v: list[list[float]]) -> list[list[float]]:
        T = np.asarray(v, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"c2w must be 4x4, got shape {T.shape}")
        R = T[:3, :3]
        if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
            raise ValueError(f"c2w last row must be [0, 0, 0, 1], got {T[3].tolist()}")
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or not np.isclose(np.linalg.det(R), 1.0, atol=1e-4):
            raise ValueError("c2w rotation part is not a proper rotation (orthonormal, det +1)")
        return v

    def intrinsics(self) -> np.ndarray:
        """3x3 intrinsics matrix K (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def camera_to_world(self) -> np.ndarray:
        """4x4 camera-to-world matrix (float64)."""
        return np.asarray(self.c2w, dtype=np.float64)


class AlohaCalibration(BaseModel):
    """All cameras of an ALOHA recording set, keyed by the camera name used in the HDF5 files."""

    model_config = ConfigDict(extra="forbid")

    world_frame: str = Field(description="name of the frame c2w maps into, e.g. mujoco_world or base")
    cameras: dict[str, CameraCalibration] = Field(min_length=1)

    @classmethod
    def schema_json(cls) -> str:
        """The JSON Schema of the calibration file, as text."""
        return json.dumps(cls.model_json_schema(), indent=2)

    @classmethod
    def load(cls, path: str | Path) -> "AlohaCalibration":
        """Read and validate a calibration file; InputError naming the file and the problem otherwise."""
        path = Path(path)
        try:
            raw = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError(path, "calibration file not found") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise InputError(path, f"calibration file is not readable JSON: {exc}") from None
        try:
            return cls.model_validate(raw)
        except ValidationError as exc:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}" for e in exc.errors()
            )
            raise InputError(path, f"invalid calibration: {problems}") from None

    def save(self, path: str | Path) -> None:
        """Write the file atomically (temporary name, then renamed into place)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(self.model_dump_json(indent=2, exclude_none=True))
        os.replace(tmp, path)

    def camera(self, name: str, source: str | Path | None = None) -> CameraCalibration:
        """The named camera, or an InputError listing the calibrated ones."""
        if name not in self.cameras:
            raise InputError(source, f"no calibration for camera {name!r}; calibrated: {sorted(self.cameras)}")
        return self.cameras[name]
