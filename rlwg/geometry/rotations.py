"""Euler angles <-> rotation matrices in the convention of docs/conventions.md, and the exponential of
rotation vectors.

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


def rotvec_to_matrix(w: Tensor) -> Tensor:
    """The rotation ``exp([w]x)`` of rotation vectors ``w (..., 3)`` (axis times angle, radians) ->
    ``(..., 3, 3)``, by Rodrigues' formula ``I + a [w]x + b [w]x^2`` with ``a = sin(theta) / theta``,
    ``b = 2 sin^2(theta / 2) / theta^2`` (no cancellation at small angles), their Taylor series below
    ``theta = 1e-4``.

    Equal to ``torch.linalg.matrix_exp`` of the skew matrix, but elementwise: no host synchronisation
    (the CUDA ``matrix_exp`` reads its scaling exponents on the host), so it runs inside a CUDA graph.
    """
    if w.shape[-1] != 3:
        raise ValueError(f"w must have shape (..., 3), got {tuple(w.shape)}")
    theta2 = (w * w).sum(-1)  # (...)
    small = theta2 < 1e-8
    theta = torch.where(small, torch.ones_like(theta2), theta2).sqrt()  # (...), 1 where small
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)  # (...)
    b = torch.where(small, 0.5 - theta2 / 24, 2 * torch.sin(theta / 2) ** 2 / theta**2)  # (...)
    x, y, z = w.unbind(-1)  # (...) each
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    rows = (
        (1 - b * (yy + zz), b * xy - a * z, b * xz + a * y),
        (b * xy + a * z, 1 - b * (xx + zz), b * yz - a * x),
        (b * xz - a * y, b * yz + a * x, 1 - b * (xx + yy)),
    )
    return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)  # (..., 3, 3)
