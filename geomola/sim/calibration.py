"""The calibration file of ALOHA recordings, as the sim recorder writes it and the converter reads it.

The model is defined once, in `geomola.schemas.calibration` (the dataset contract's room), and
re-exported here so that recorder and converter cannot drift apart: per camera OpenCV pinhole
intrinsics (fx, fy, cx, cy at width x height, integer pixel indices as coordinates), a 4x4
camera-to-world `c2w` (x right, y down, z forward; metres) into `world_frame`, and an optional
`depth_scale` (metres per stored depth unit). The recorder writes world_frame "mujoco_world"
(the gym-aloha scene's frame, so `model_to_world` is left out: identity) and depth_scale 1.0.
"""

from __future__ import annotations

import json

from geomola.schemas.calibration import AlohaCalibration, CameraCalibration, load_calibration

__all__ = ["AlohaCalibration", "CameraCalibration", "load_calibration", "schema_json"]


def schema_json() -> str:
    """The JSON Schema of the calibration file, as text (the same as schemas/calibration.schema.json)."""
    return json.dumps(AlohaCalibration.model_json_schema(), indent=2)
