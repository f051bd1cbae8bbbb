"""Pure, batched, differentiable camera geometry in the conventions of docs/conventions.md.

Ours rather than roma's or kornia's: in ``benchmarks/geometry_libs.py`` (``benchmarks/RESULTS.md``) it is
as accurate and faster for Euler angles and back-projection, and ties on Umeyama and SE(3) algebra.
"""

from rlwg.geometry.alignment import align_scale_lstsq, umeyama
from rlwg.geometry.camera import backproject, default_intrinsics, pixel_grid, project
from rlwg.geometry.rotations import euler_to_matrix, matrix_to_euler, quaternion_to_matrix, rotvec_to_matrix
from rlwg.geometry.se3 import (
    actions_to_poses,
    compose,
    consecutive_relative_poses,
    invert,
    poses_to_actions,
    relative_pose,
)

__all__ = [
    "default_intrinsics",
    "actions_to_poses",
    "align_scale_lstsq",
    "backproject",
    "compose",
    "consecutive_relative_poses",
    "euler_to_matrix",
    "invert",
    "matrix_to_euler",
    "pixel_grid",
    "poses_to_actions",
    "project",
    "quaternion_to_matrix",
    "relative_pose",
    "rotvec_to_matrix",
    "umeyama",
]
