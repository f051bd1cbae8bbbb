"""Euler angles <-> rotation matrices in the convention of docs/conventions.md.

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


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices of unit quaternions ``q (..., 4)`` in ``(w, x, y, z)`` order -> ``(..., 3, 3)``.

    ``q`` and ``-q`` give the same rotation. The quaternion is normalised first, so a file's rounding
    does not leave the matrix off the rotation group; callers that must reject non-unit input check
    the norm themselves.
    """
    if q.shape[-1] != 4:
        raise ValueError(f"q must have shape (..., 4) = (w, x, y, z), got {tuple(q.shape)}")
    w, x, y, z = (q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)).unbind(-1)  # (...) each
    rows = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)  # (..., 3, 3)
