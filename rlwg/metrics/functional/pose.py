"""Pose errors of Table 2: translation ``T = -r_trans`` (metres) and rotation ``R = -r_rot`` (radians)."""

from __future__ import annotations

import torch
from torch import Tensor

from rlwg.rewards.functional import rotation_reward, translation_reward

REDUCTIONS = ("mean", "none")


def _check_finite(x: Tensor, name: str) -> None:
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} holds NaN or inf; drop the sequences the evaluator could not read first")


def _reduce(errors: Tensor, reduction: str) -> Tensor:
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    return errors.mean() if reduction == "mean" else errors


def _translation_error_update(t_est: Tensor, t_cmd: Tensor, scale: str, est_scale: Tensor | None) -> Tensor:
    """Per-sequence translation error ``(B,)`` of ``(B, T, 3)`` evaluated frames."""
    errors = -translation_reward(t_est, t_cmd, scale=scale, est_scale=est_scale)  # (B,)
    _check_finite(t_est, "t_est")
    _check_finite(t_cmd, "t_cmd")
    if scale == "evaluator" and est_scale is not None:
        _check_finite(torch.as_tensor(est_scale), "est_scale")
    return errors


def _is_rotation(R: Tensor, atol: float) -> Tensor:
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    orthonormal = (R @ R.transpose(-1, -2) - eye).abs().amax(dim=(-1, -2)) <= atol  # (...)
    return orthonormal & (torch.linalg.det(R) > 0)


def _rotation_error_update(R_est: Tensor, R_cmd: Tensor, atol: float = 1e-3) -> Tensor:
    """Per-sequence rotation error ``(B,)`` of ``(B, T, 3, 3)`` inputs, after checking they are rotations."""
    errors = -rotation_reward(R_est, R_cmd)  # (B,)
    for name, R in (("R_est", R_est), ("R_cmd", R_cmd)):
        _check_finite(R, name)
        if not _is_rotation(R, atol).all():
            raise ValueError(
                f"{name} holds matrices that are not proper rotations (R R^T = I, det R = +1, to {atol}); "
                "project them onto SO(3) first"
            )
    return errors


def translation_error(
    t_est: Tensor,
    t_cmd: Tensor,
    *,
    scale: str = "none",
    est_scale: Tensor | None = None,
    reduction: str = "mean",
) -> Tensor:
    """``T = mean_t ||s t^e_t - t_t||^2 + ||s t^e_T - t_T||^2`` per sequence, averaged or ``(B,)``.

    Inputs ``(B, T, 3)`` over the evaluated frames; ``scale`` / ``est_scale`` as in
    :func:`rlwg.rewards.translation_reward`.
    """
    return _reduce(_translation_error_update(t_est, t_cmd, scale, est_scale), reduction)


def rotation_error(R_est: Tensor, R_cmd: Tensor, *, reduction: str = "mean") -> Tensor:
    """``R = sum_t angle(R^e_t R_t^T)`` per sequence (radians), averaged (``"mean"``) or ``(B,)``."""
    return _reduce(_rotation_error_update(R_est, R_cmd), reduction)


def _mean_std_compute(total: Tensor, total_sq: Tensor, count: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and population std (float32) from float64 running sums; NaN before any sequence is seen."""
    n = count.to(torch.float64)
    mean = total / n
    var = (total_sq / n - mean.square()).clamp_min(0.0)
    return mean.float(), var.sqrt().float()
