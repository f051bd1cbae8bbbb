"""Pinhole back-projection and projection with OpenCV intrinsics ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.

Pixel ``(row i, column j)`` has its centre at ``(u, v) = (j, i)`` (docs/conventions.md).
"""

import math

import torch
from torch import Tensor


def _intrinsics(K: Tensor, extra_dims: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``fx, fy, cx, cy`` of ``K (..., 3, 3)``, each ``(..., 1 x extra_dims)`` so they broadcast."""
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must have shape (..., 3, 3), got {tuple(K.shape)}")
    shape = K.shape[:-2] + (1,) * extra_dims
    return tuple(K[..., r, c].reshape(shape) for r, c in ((0, 0), (1, 1), (0, 2), (1, 2)))


def pixel_grid(H: int, W: int, *, device=None, dtype=torch.float32) -> tuple[Tensor, Tensor]:
    """Pixel-centre coordinates ``(u (H, W), v (H, W))``: ``u`` the column, ``v`` the row."""
    v, u = torch.meshgrid(
        torch.arange(H, device=device, dtype=dtype),
        torch.arange(W, device=device, dtype=dtype),
        indexing="ij",
    )
    return u, v


def backproject(depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points ``(..., H, W, 3)`` of z-depth maps ``(..., H, W)``, intrinsics ``K (..., 3, 3)``.

    ``K``'s batch dimensions are the leading dimensions of ``depth`` (or broadcast to them).
    """
    if depth.dim() < 2:
        raise ValueError(f"depth must have shape (..., H, W), got {tuple(depth.shape)}")
    H, W = depth.shape[-2:]
    fx, fy, cx, cy = _intrinsics(K, 2)  # (..., 1, 1)
    u, v = pixel_grid(H, W, device=depth.device, dtype=depth.dtype)  # (H, W)
    x = (u - cx) / fx * depth  # (..., H, W)
    y = (v - cy) / fy * depth  # (..., H, W)
    return torch.stack(torch.broadcast_tensors(x, y, depth), dim=-1)  # (..., H, W, 3)


def project(points: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Pixels ``uv (..., *P, 2)`` and depths ``z (..., *P)`` of camera-frame points ``(..., *P, 3)``.

    ``K (..., 3, 3)`` carries the leading batch dimensions; the remaining point dimensions ``*P`` are
    inferred from the ranks. Points with ``z <= 0`` are behind the camera: their ``uv`` is not
    meaningful and callers mask them with ``z``.
    """
    if points.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {tuple(points.shape)}")
    extra = points.dim() - 1 - (K.dim() - 2)
    if extra < 0:
        raise ValueError(f"K {tuple(K.shape)} has more batch dimensions than points {tuple(points.shape)}")
    fx, fy, cx, cy = _intrinsics(K, extra)  # (..., 1 x extra)
    z = points[..., 2]  # (..., *P)
    u = fx * points[..., 0] / z + cx  # (..., *P)
    v = fy * points[..., 1] / z + cy  # (..., *P)
    return torch.stack([u, v], dim=-1), z


def default_intrinsics(H: int, W: int, hfov_deg: float = 70.0) -> torch.Tensor:
    """``(3, 3)`` pinhole intrinsics of an ``H x W`` image with horizontal field of view ``hfov_deg``:
    ``fx = fy = (W / 2) / tan(hfov / 2)``, principal point on the image centre ``((W - 1) / 2, (H - 1) / 2)``
    (OpenCV pixel centres, docs/conventions.md). The synthetic world's camera and the embedded evaluator's."""
    if H <= 0 or W <= 0 or not 0.0 < hfov_deg < 180.0:
        raise ValueError(f"need H, W > 0 and 0 < hfov_deg < 180, got H={H}, W={W}, hfov_deg={hfov_deg}")
    f = (W / 2) / math.tan(math.radians(hfov_deg) / 2)
    return torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])
