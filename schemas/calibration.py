"""The camera calibration file of ALOHA recordings: per camera intrinsics and camera-to-world pose.

Stock ALOHA HDF5 files hold no camera model, so `geomola convert aloha` needs one from the user.
Conventions are the toolkit's: OpenCV cameras (x right, y down, z forward, positive focal
lengths), pixel (u, v) = (column, row) with integer indices used directly as coordinates, `c2w`
a 4x4 rigid camera-to-world transform in metres, in the frame named by `world_frame`.
`depth_scale` is metres per stored depth unit (absent: millimetres for uint16 depth, metres for
float depth). `model_to_world` (optional) maps the forward-kinematics model's world frame
(gym-aloha's MuJoCo scene) into `world_frame`; absent means they are the same frame.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from geomola.errors import InputError

CALIBRATION_EXAMPLE = {
    "world_frame": "world",
    "cameras": {
        "cam_high": {
            "fx": 600.0,
            "fy": 600.0,
            "cx": 320.0,
            "cy": 240.0,
            "width": 640,
            "height": 480,
            "depth_scale": 0.001,
            "c2w": [[1, 0, 0, 0.0], [0, -1, 0, 0.6], [0, 0, -1, 0.8], [0, 0, 0, 1]],
        }
    },
}


PRINCIPAL_MARGIN = 0.1  # cx, cy may lie this fraction of the image size outside it (cropped calibrations)


def _check_rigid(value: list[list[float]], name: str) -> list[list[float]]:
    """A 4x4 rigid transform (orthonormal rotation, det +1, last row 0 0 0 1), or ValueError."""
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} holds non-finite values")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or not np.isclose(np.linalg.det(R), 1.0, atol=1e-4):
        raise ValueError(f"{name} rotation part is not a proper rotation (orthonormal, det +1)")
    return value


class CameraCalibration(BaseModel):
    """One camera: OpenCV pinhole intrinsics at the stored image size and its camera-to-world pose.

    Values must be JSON numbers (strict: `"fx": "148"` is refused, not read as 148), finite, and
    the principal point must lie in the image (or within 10% of its size outside it).
    """

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    fx: float = Field(gt=0, description="focal length along x (columns), pixels")
    fy: float = Field(gt=0, description="focal length along y (rows), pixels")
    cx: float = Field(description="principal point column, pixels (integer indices as coordinates)")
    cy: float = Field(description="principal point row, pixels")
    width: int = Field(gt=0, description="image width in pixels the intrinsics refer to")
    height: int = Field(gt=0, description="image height in pixels")
    c2w: list[list[float]] = Field(description="4x4 camera-to-world, OpenCV camera axes, metres")
    depth_scale: float | None = Field(
        default=None,
        gt=0,
        description="metres per stored depth unit; absent: 0.001 for uint16 depth, 1.0 for float depth",
    )

    @field_validator("c2w")
    @classmethod
    def _rigid(cls, v: list[list[float]]) -> list[list[float]]:
        return _check_rigid(v, "c2w")

    @model_validator(mode="after")
    def _principal_point_in_image(self) -> CameraCalibration:
        for name, value, size in (("cx", self.cx, self.width), ("cy", self.cy, self.height)):
            margin = PRINCIPAL_MARGIN * size
            if not -margin <= value <= size + margin:
                raise ValueError(f"principal point {name}={value} lies outside the {self.width}x{self.height} image")
        return self

    def intrinsics(self) -> np.ndarray:
        """3x3 intrinsics matrix K (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def camera_to_world(self) -> np.ndarray:
        """4x4 camera-to-world matrix (float64)."""
        return np.asarray(self.c2w, dtype=np.float64)


class AlohaCalibration(BaseModel):
    """All cameras of an ALOHA recording set, keyed by the camera name used in the HDF5 files."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    world_frame: str = Field(default="world", description="name of the frame c2w maps into, e.g. mujoco_world or base")
    cameras: dict[str, CameraCalibration] = Field(min_length=1)
    model_to_world: list[list[float]] | None = Field(
        default=None,
        description="4x4 transform from the forward-kinematics model's world (gym-aloha's MuJoCo scene) to world_frame; absent: identity",
    )

    @field_validator("model_to_world")
    @classmethod
    def _rigid(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        return None if v is None else _check_rigid(v, "model_to_world")

    def model_to_world_matrix(self) -> np.ndarray:
        """4x4 transform from the FK model's world frame into world_frame (identity when absent)."""
        return np.eye(4) if self.model_to_world is None else np.asarray(self.model_to_world, dtype=np.float64)

    def camera(self, name: str, source: str | Path | None = None) -> CameraCalibration:
        """The named camera, or an InputError listing the calibrated ones."""
        if name not in self.cameras:
            raise InputError(source, f"no calibration for camera {name!r}; calibrated: {sorted(self.cameras)}")
        return self.cameras[name]

    @classmethod
    def schema_json(cls) -> str:
        """The JSON Schema of the calibration file, as text."""
        return json.dumps(calibration_json_schema(), indent=2, sort_keys=True)

    @classmethod
    def load(cls, path: str | Path) -> AlohaCalibration:
        """Read and validate a calibration file (same as load_calibration)."""
        return load_calibration(path)

    def save(self, path: str | Path) -> None:
        """Write the file atomically (temporary name, then renamed into place)."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(self.model_dump_json(indent=2, exclude_none=True))
        os.replace(tmp, path)


def load_calibration(path: str | Path) -> AlohaCalibration:
    """Read and validate a calibration JSON file; InputError naming the file and the problem."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, "calibration file not found\n" + calibration_help()) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(path, f"calibration file is not readable JSON ({exc})") from None
    try:
        return AlohaCalibration.model_validate(raw)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc']) or '<root>'}: {e['msg']}" for e in exc.errors())
        raise InputError(path, f"invalid calibration: {problems}") from None


def calibration_help() -> str:
    """How to write a calibration file: the text shown when one is missing."""
    return (
        "ALOHA recordings hold no camera intrinsics or extrinsics. Write a calibration JSON file with, per camera "
        "named as in /observations/images, OpenCV intrinsics (fx, fy, cx, cy in pixels at the stored width x height) "
        "and c2w, the 4x4 camera-to-world transform (OpenCV axes: x right, y down, z forward; metres); depth_scale is "
        "metres per stored depth unit (optional). Pass it with --calibration FILE or put it at RAW/calibration.json. "
        "Example:\n" + json.dumps(CALIBRATION_EXAMPLE, indent=1)
    )


def missing_calibration_message(raw: str | Path) -> str:
    """The error text for a conversion started without a calibration."""
    return (
        f"no camera calibration given (looked for --calibration and {Path(raw) / 'calibration.json'}). "
        + calibration_help()
    )


def calibration_json_schema() -> dict:
    """The JSON Schema of the calibration file, generated from AlohaCalibration (as schemas/generate.py writes it)."""
    schema = AlohaCalibration.model_json_schema()
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = "https://geomola.dev/schemas/calibration.schema.json"
    return schema


def write_calibration_schema(path: str | Path | None = None) -> Path:
    """Write calibration.schema.json (next to this module by default); returns the path."""
    path = Path(path) if path else Path(__file__).with_name("calibration.schema.json")
    path.write_text(json.dumps(calibration_json_schema(), indent=2, sort_keys=True) + "\n")
    return path
