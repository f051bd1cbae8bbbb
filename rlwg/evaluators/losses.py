"""The supervised losses of TinyGeometryNet's training against exact geometry: rotation geodesic,
log-depth L1 (whole, or split into clip scale, frame scale and scale-free shape), and the frame-to-frame
consistency of the depth error along the true correspondences."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from rlwg.geometry import backproject, consecutive_relative_poses, project


def geodesic_loss(R_pred: Tensor, R_true: Tensor, eps: float = 1e-7) -> Tensor:
    """Rotation angle of ``R_pred R_true^T`` in radians, smoothed at 0 so its gradient stays finite."""
    M = R_pred @ R_true.transpose(-1, -2)  # (..., 3, 3)
    w = torch.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1
    )
    s = 0.5 * (w.pow(2).sum(-1) + eps).sqrt()  # (...) sin(angle)
    c = 0.5 * (M.diagonal(dim1=-2, dim2=-1).sum(-1) - 1)  # (...) cos(angle)
    return torch.atan2(s, c)


def _log_error(log_pred: Tensor, depth: Tensor) -> tuple[Tensor, Tensor]:
    """``(e, ok)``: the log-depth error ``log_pred - log depth`` (0 where invalid) and where the true depth
    is valid (finite and positive; sky is not)."""
    ok = depth.isfinite() & (depth > 0)  # (B, T, H, W)
    log_true = torch.where(ok, depth.clamp_min(1e-6).log(), torch.zeros_like(depth))  # (B, T, H, W)
    err = torch.where(ok, log_pred - log_true, torch.zeros_like(log_pred))  # (B, T, H, W)
    return err, ok


def _gradient_l1(err: Tensor, ok: Tensor) -> Tensor:
    """Mean L1 of the spatial differences of ``err`` over the pixel pairs valid on both sides."""
    okx, oky = ok[..., 1:] & ok[..., :-1], ok[..., 1:, :] & ok[..., :-1, :]
    gx = (err[..., 1:] - err[..., :-1]).abs() * okx  # (B, T, H, W-1)
    gy = (err[..., 1:, :] - err[..., :-1, :]).abs() * oky  # (B, T, H-1, W)
    return (gx.sum() + gy.sum()) / (okx.sum() + oky.sum()).clamp_min(1)


def log_depth_loss(log_pred: Tensor, depth: Tensor) -> Tensor:
    """L1 on log-depth plus L1 on its spatial gradients (sharp, consistent edges) over valid pixels."""
    err, ok = _log_error(log_pred, depth)  # (B, T, H, W) each
    return err.abs().sum() / ok.sum().clamp_min(1) + _gradient_l1(err, ok)


def _masked_mean(x: Tensor, ok: Tensor, dims: tuple[int, ...]) -> Tensor:
    """Mean of ``x`` over ``dims`` where ``ok`` (0 where nothing is valid)."""
    return (x * ok).sum(dims) / ok.sum(dims).clamp_min(1)


def depth_loss_terms(log_pred: Tensor, depth: Tensor) -> dict[str, Tensor]:
    """The log-depth error ``e = log_pred - log depth`` of ``(B, T, H, W)`` maps split into scalars:

    - ``clip_scale``: mean over clips of ``|m_c|``, ``m_c`` the mean of ``e`` over the clip's valid
      pixels (the clip-wide metric scale, ``exp(m_c)``);
    - ``frame_scale``: mean over clips and frames of ``|m_ct - m_c|``, ``m_ct`` the frame's mean error
      (the per-frame scale's drift within a clip);
    - ``shape``: mean over valid pixels of ``|e - m_c|`` (scale-free relative depth);
    - ``grad``: L1 of the spatial gradients of ``e`` (as in :func:`log_depth_loss`).

    Pixels with a non-finite or non-positive true depth (sky) are ignored; a clip or frame without a
    valid pixel contributes zero.
    """
    if log_pred.shape != depth.shape or log_pred.dim() != 4:
        raise ValueError(
            f"need log_pred and depth of one shape (B, T, H, W), got {log_pred.shape}, {depth.shape}"
        )
    err, ok = _log_error(log_pred, depth)  # (B, T, H, W) each
    okf = ok.to(log_pred.dtype)
    m_clip = _masked_mean(err, okf, (1, 2, 3))  # (B,)
    m_frame = _masked_mean(err, okf, (2, 3))  # (B, T)
    has_clip, has_frame = ok.flatten(1).any(1), ok.flatten(2).any(2)  # (B,), (B, T)
    clip_scale = (m_clip.abs() * has_clip).sum() / has_clip.sum().clamp_min(1)
    frame_scale = ((m_frame - m_clip[:, None]).abs() * has_frame).sum() / has_frame.sum().clamp_min(1)
    shape = ((err - m_clip.view(-1, 1, 1, 1)).abs() * okf).sum() / okf.sum().clamp_min(1)
    grad = _gradient_l1(err, ok)
    return {"clip_scale": clip_scale, "frame_scale": frame_scale, "shape": shape, "grad": grad}


def temporal_depth_loss(
    log_pred: Tensor, depth: Tensor, R: Tensor, t: Tensor, K: Tensor, occlusion_tol: float = 0.02
) -> Tensor:
    """Frame-to-frame consistency of the predicted depth along the TRUE geometry.

    For each consecutive pair ``(t, t+1)`` every pixel ``p`` of frame ``t`` with a true depth is carried
    into frame ``t+1`` with the true depth and relative pose (``X' = R_rel X + t_rel``, ``p' = pi(X')``);
    where frame ``t+1`` truly sees that point (inside the image, all four bilinear neighbours valid, and
    the true depth there within ``occlusion_tol`` (relative) of ``z'``: not occluded), the loss is the
    mean of ``|e_{t+1}(p') - e_t(p)|`` with ``e = log_pred - log depth`` (``e_{t+1}`` bilinear at
    ``p'``). Zero when the prediction is the truth times any per-clip constant; what DTRI asks of a
    depth map (the next frame's depth agrees with the carried one) up to the pose.

    ``log_pred, depth (B, T, H, W)``, poses relative to frame 0 ``R (B, T, 3, 3), t (B, T, 3)``,
    intrinsics ``K (3, 3)`` -> scalar.
    """
    B, T, H, W = depth.shape
    if log_pred.shape != depth.shape or R.shape != (B, T, 3, 3) or t.shape != (B, T, 3) or T < 2:
        raise ValueError(
            "need log_pred, depth (B, T>=2, H, W), R (B, T, 3, 3), t (B, T, 3); got "
            f"{tuple(log_pred.shape)}, {tuple(depth.shape)}, {tuple(R.shape)}, {tuple(t.shape)}"
        )
    K = K.to(depth.device, torch.float32)
    err, ok = _log_error(log_pred.float(), depth)  # (B, T, H, W) each
    R_rel, t_rel = consecutive_relative_poses(R.float(), t.float())  # (B, T-1, 3, 3), (B, T-1, 3)
    d0 = torch.where(ok[:, :-1], depth[:, :-1], torch.ones_like(depth[:, :-1]))  # (B, T-1, H, W)
    X = backproject(d0, K)  # (B, T-1, H, W, 3)
    X = torch.einsum("btij,bthwj->bthwi", R_rel, X) + t_rel[:, :, None, None]  # (B, T-1, H, W, 3)
    uv, z = project(X, K)  # (B, T-1, H, W, 2), (B, T-1, H, W)
    grid = torch.stack([2 * uv[..., 0] / (W - 1) - 1, 2 * uv[..., 1] / (H - 1) - 1], -1)  # (B, T-1, H, W, 2)
    inside = ok[:, :-1] & (z > 1e-3) & (grid.abs() <= 1).all(-1)  # (B, T-1, H, W)
    grid = torch.where(inside[..., None], grid, torch.zeros_like(grid)).flatten(0, 1)  # (B(T-1), H, W, 2)
    nxt = torch.stack(
        [err[:, 1:], ok[:, 1:].float(), torch.where(ok[:, 1:], depth[:, 1:], torch.zeros_like(depth[:, 1:]))],
        2,
    ).flatten(0, 1)  # (B(T-1), 3, H, W): error, validity, true depth of frame t+1
    s = F.grid_sample(nxt, grid, mode="bilinear", align_corners=True).view(B, T - 1, 3, H, W)
    seen = inside & (s[:, :, 1] > 1 - 1e-4) & ((s[:, :, 2] - z).abs() <= occlusion_tol * z)  # (B, T-1, H, W)
    diff = (s[:, :, 0] - err[:, :-1]).abs()  # (B, T-1, H, W)
    return (diff * seen).sum() / seen.sum().clamp_min(1)
