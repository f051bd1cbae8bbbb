"""Euler angles <-> rotation matrices in the convention of CONVENTIONS.md.

``R = R_y(yaw) @ R_x(pitch) @ R_z(roll)``: yaw about the camera's y axis (down), pitch about x
(right), roll about z (forward), angles in radians, right-handed, OpenCV camera axes.
"""

import torch
from torch import Tensor


def euler_to_matrix(roll: Tensor, pitch: Tensor, yaw: Tensor) -> Tensor:
    """Rotation matrices ``R_y(yaw) R_x(pitch) R_z(roll)`` for broadcastable angle tensors ``(...)``.

    Returns ``(..., 3, 3)``. Written out in closed form (rather than three matmuls) so it stays one
    fused elementwise pass and is exactly differentiable.
    """
    roll, pitch, yaw = torch.broadcast_tensors(roll, pitch, yaw)
    cr, sr = torch.cos(roll), torch.sin(roll)  # (...)
    cp, sp = torch.cos(pitch), torch.sin(pitch)  # (...)
    cy, sy = torch.cos(yaw), torch.sin(yaw)  # (...)
    rows = (
        (cy * cr + sy * sp * sr, -cy * sr + sy * sp * cr, sy * cp),
        (cp * sr, cp * cr, -sp),
        (-sy * cr + cy * sp * sr, sy * sr + cy * sp * cr, cy * cp),
    )
    return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)  # (..., 3, 3)


def matrix_to_euler(R: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Inverse of :func:`euler_to_matrix`: ``(roll, pitch, yaw)``, each ``(...)``.

    ``pitch`` lies in ``[-pi/2, pi/2]``, ``roll`` and ``yaw`` in ``(-pi, pi]``. The inverse is exact away
    from gimbal lock (``|pitch| = pi/2``), where only ``roll + yaw`` is defined.
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    # atan2 of the column norm rather than asin keeps the pitch well conditioned near +-pi/2.
    pitch = torch.atan2(-R[..., 1, 2], torch.hypot(R[..., 1, 0], R[..., 1, 1]))  # (...)
    roll = torch.atan2(R[..., 1, 0], R[..., 1, 1])  # (...)
    yaw = torch.atan2(R[..., 0, 2], R[..., 2, 2])  # (...)
    return roll, pitch, yaw
