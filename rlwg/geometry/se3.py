"""Rigid transforms ``(R, t)`` acting as ``X -> R @ X + t``, and 6-DoF actions.

A pose ``T_0t = (R_t, t_t)`` carries camera-t points into camera 0 (docs/conventions.md); an action is
that pose written as ``(x, y, z, roll, pitch, yaw)``.
"""

import torch
from torch import Tensor

from rlwg.geometry.rotations import euler_to_matrix, matrix_to_euler


def _check_pose(R: Tensor, t: Tensor) -> None:
    if R.shape[-2:] != (3, 3) or t.shape[-1] != 3:
        raise ValueError(f"expected R (..., 3, 3) and t (..., 3), got {tuple(R.shape)} and {tuple(t.shape)}")


def actions_to_poses(actions: Tensor) -> tuple[Tensor, Tensor]:
    """``(x, y, z, roll, pitch, yaw)`` ``(..., 6)`` -> ``(R (..., 3, 3), t (..., 3))``."""
    if actions.shape[-1] != 6:
        raise ValueError(
            f"actions must have shape (..., 6) = (x, y, z, roll, pitch, yaw), got {tuple(actions.shape)}"
        )
    R = euler_to_matrix(actions[..., 3], actions[..., 4], actions[..., 5])  # (..., 3, 3)
    return R, actions[..., :3]


def poses_to_actions(R: Tensor, t: Tensor) -> Tensor:
    """``(R (..., 3, 3), t (..., 3))`` -> actions ``(..., 6)``; inverse of :func:`actions_to_poses`."""
    _check_pose(R, t)
    roll, pitch, yaw = matrix_to_euler(R)  # (...)
    return torch.cat([t, torch.stack([roll, pitch, yaw], dim=-1)], dim=-1)  # (..., 6)


def compose(R1: Tensor, t1: Tensor, R2: Tensor, t2: Tensor) -> tuple[Tensor, Tensor]:
    """``T1 @ T2``: apply ``T2`` first, then ``T1``."""
    _check_pose(R1, t1)
    _check_pose(R2, t2)
    R = R1 @ R2  # (..., 3, 3)
    t = (R1 @ t2.unsqueeze(-1)).squeeze(-1) + t1  # (..., 3)
    return R, t


def invert(R: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """``T^-1 = (R^T, -R^T t)``."""
    _check_pose(R, t)
    Rt = R.transpose(-1, -2)  # (..., 3, 3)
    return Rt, -(Rt @ t.unsqueeze(-1)).squeeze(-1)


def relative_pose(R_s: Tensor, t_s: Tensor, R_d: Tensor, t_d: Tensor) -> tuple[Tensor, Tensor]:
    """``T_d^-1 @ T_s``: carries camera-s points into camera d, given both poses in a common frame."""
    return compose(*invert(R_d, t_d), R_s, t_s)


def consecutive_relative_poses(R: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Relative poses of consecutive frames: ``X_{t+1} = R_rel[t] @ X_t + t_rel[t]``.

    ``R (..., T, 3, 3), t (..., T, 3)`` -> ``(R_rel (..., T-1, 3, 3), t_rel (..., T-1, 3))``.
    """
    _check_pose(R, t)
    if R.dim() < 3 or R.shape[-3] < 2:
        raise ValueError(f"need at least two frames along dim -3 of R, got {tuple(R.shape)}")
    return relative_pose(R[..., :-1, :, :], t[..., :-1, :], R[..., 1:, :, :], t[..., 1:, :])
