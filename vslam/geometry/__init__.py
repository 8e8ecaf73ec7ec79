"""Math layer: SO(3)/SE(3)/SE(2) on batches, quaternions, camera models.

Tangent convention, used everywhere in vslam (the same as GTSAM's Pose3):
    a 6-vector xi = [omega (rotation, rad), v (translation part)], rotation first.
Perturbations are applied on the right: X ⊞ d = X @ Exp(d).
Poses are T_w_c: 4x4 float64 mapping camera coordinates to world coordinates.
"""

from vslam.geometry.so3 import (
    hat,
    so3_exp,
    so3_log,
    quat_to_rotmat,
    rotmat_to_quat,
    rotation_angle,
    project_to_so3,
)
from vslam.geometry.se3 import (
    se3_exp,
    se3_log,
    se3_inverse,
    se3_compose,
    se3_adjoint,
    make_pose,
    relative_poses,
)
from vslam.geometry.camera import StereoCamera

__all__ = [
    "hat",
    "so3_exp",
    "so3_log",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "rotation_angle",
    "project_to_so3",
    "se3_exp",
    "se3_log",
    "se3_inverse",
    "se3_compose",
    "se3_adjoint",
    "make_pose",
    "relative_poses",
    "StereoCamera",
]
