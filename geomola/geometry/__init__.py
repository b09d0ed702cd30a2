"""Geometry: OpenCV cameras, back-projection, rotations (xyzw quaternions, Euler, 6D), FPS, crops."""

from geomola.geometry.backproject import (
    RayCache,
    backproject_np,
    backproject_torch,
    calvin_deproject_reference,
    decode_rlbench_depth_png,
    encode_rlbench_depth_png,
    rlbench_depth_to_metres,
)
from geomola.geometry.cameras import (
    intrinsics_from_fov,
    intrinsics_matrix,
    invert_rigid,
    is_rigid,
    look_at_view_matrix,
    opencv_c2w_from_opengl_view,
    opengl_to_opencv_c2w,
    project_points,
    rlbench_to_opencv,
    scale_intrinsics,
)
from geomola.geometry.crop import crop_points_to_bounds, denormalise_from_bounds, normalise_to_bounds
from geomola.geometry.fps import farthest_point_sampling, fps_ratio
from geomola.geometry.rotations import (
    axis_angle_from_matrix,
    euler_xyz_to_matrix,
    euler_xyz_to_quat_xyzw,
    geodesic_angle,
    geodesic_angle_np,
    geodesic_angle_torch,
    matrix_to_6d,
    matrix_to_6d_np,
    matrix_to_6d_torch,
    matrix_to_euler_xyz,
    matrix_to_quat_xyzw,
    matrix_to_quat_xyzw_np,
    matrix_to_quat_xyzw_torch,
    quat_angle_xyzw,
    quat_canonical,
    quat_conjugate_xyzw,
    quat_multiply_xyzw,
    quat_normalize,
    quat_slerp_xyzw,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_6d,
    quat_xyzw_to_6d_np,
    quat_xyzw_to_6d_torch,
    quat_xyzw_to_euler_xyz,
    quat_xyzw_to_matrix,
    quat_xyzw_to_matrix_np,
    quat_xyzw_to_matrix_torch,
    quat_xyzw_to_wxyz,
    rotation_6d_to_matrix,
    rotation_6d_to_matrix_np,
    rotation_6d_to_matrix_torch,
    rotation_6d_to_quat_xyzw,
    rotation_6d_to_quat_xyzw_np,
    rotation_6d_to_quat_xyzw_torch,
    rpy_matrix,
)

__all__ = [
    # cameras
    "intrinsics_matrix", "intrinsics_from_fov", "look_at_view_matrix", "opengl_to_opencv_c2w",
    "opencv_c2w_from_opengl_view", "rlbench_to_opencv", "scale_intrinsics", "is_rigid",
    "project_points", "invert_rigid",
    # back-projection and depth encodings
    "RayCache", "backproject_np", "backproject_torch", "rlbench_depth_to_metres", "decode_rlbench_depth_png",
    "encode_rlbench_depth_png", "calvin_deproject_reference",
    # rotations
    "quat_normalize", "quat_canonical", "quat_conjugate_xyzw", "quat_wxyz_to_xyzw",
    "quat_xyzw_to_wxyz", "quat_multiply_xyzw", "quat_slerp_xyzw", "quat_angle_xyzw",
    "quat_xyzw_to_matrix", "quat_xyzw_to_matrix_np", "quat_xyzw_to_matrix_torch",
    "matrix_to_quat_xyzw", "matrix_to_quat_xyzw_np", "matrix_to_quat_xyzw_torch",
    "geodesic_angle", "geodesic_angle_np", "geodesic_angle_torch", "axis_angle_from_matrix",
    "euler_xyz_to_matrix", "matrix_to_euler_xyz", "euler_xyz_to_quat_xyzw",
    "quat_xyzw_to_euler_xyz", "rpy_matrix",
    "matrix_to_6d", "matrix_to_6d_np", "matrix_to_6d_torch",
    "rotation_6d_to_matrix", "rotation_6d_to_matrix_np", "rotation_6d_to_matrix_torch",
    "quat_xyzw_to_6d", "quat_xyzw_to_6d_np", "quat_xyzw_to_6d_torch", "rotation_6d_to_quat_xyzw",
    "rotation_6d_to_quat_xyzw_np", "rotation_6d_to_quat_xyzw_torch",
    # sampling and workspace bounds
    "farthest_point_sampling", "fps_ratio",
    "crop_points_to_bounds", "normalise_to_bounds", "denormalise_from_bounds",
]
