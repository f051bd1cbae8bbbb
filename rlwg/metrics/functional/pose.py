"""Pose scores (paper 3.2, Table 2): translation ``T`` (metres) and rotation ``R`` (radians), lower is better.

The one home of their arithmetic and input checks. ``sequence_translation_error`` and
``sequence_rotation_error`` score each sequence, NaN where there is no evidence (a NaN estimate or
evaluator scale), which is what the rewards negate (``r_trans = -T``, ``r_rot = -R``);
``translation_error`` and ``rotation_error`` are Table 2's metrics, which refuse NaN and non-rotations.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rlwg.geometry import align_scale_lstsq
from rlwg.metrics.functional._checks import check_trajectories
from rlwg.ops import so3_geodesic

SCALE_MODES = ("none", "evaluator", "lstsq")
REDUCTIONS = ("mean", "none")


def check_scale_mode(scale: str, who: str) -> None:
    """Raise a ValueError naming ``who`` unless ``scale`` is one of :data:`SCALE_MODES`."""
    if scale not in SCALE_MODES:
        raise ValueError(f"{who} scale must be one of {SCALE_MODES}, got {scale!r}")


def translation_scale(
    t_est: Tensor, t_cmd: Tensor, *, scale: str = "none", est_scale: Tensor | None = None
) -> Tensor:
    """The factor ``s (B,)`` that the translation score multiplies ``t_est`` by before comparing.

    ``"none"``: 1 (the evaluator is metric). ``"evaluator"``: the evaluator's own metric scale
    ``est_scale (B,)`` (``None`` means already metric, so 1), each value > 0 or NaN (no scale read: the
    score is NaN, an invalid rollout); zero, negative or infinite scales raise. ``"lstsq"``: the
    closed-form least-squares scale of ``t_est`` against the command, ``argmin_s sum_t ||s t^e_t - t_t||^2``
    (0 for an estimate with no motion, which carries no scale).
    """
    check_trajectories(t_est, t_cmd, (3,), "t")
    check_scale_mode(scale, "translation_scale")
    B = t_est.shape[0]
    if scale == "none":
        return torch.ones(B, dtype=t_est.dtype, device=t_est.device)
    if scale == "evaluator":
        if est_scale is None:
            return torch.ones(B, dtype=t_est.dtype, device=t_est.device)
        est_scale = torch.as_tensor(est_scale, dtype=t_est.dtype, device=t_est.device)
        if est_scale.shape != (B,):
            raise ValueError(f"est_scale must have shape (B,) = ({B},), got {tuple(est_scale.shape)}")
        impossible = ~(est_scale.isnan() | (est_scale.isfinite() & (est_scale > 0)))  # (B,)
        if bool(impossible.any()):
            k = int(impossible.nonzero()[0, 0])
            raise ValueError(
                f"est_scale must be > 0 (a metric scale) or NaN (none read), got {float(est_scale[k])} for "
                f"sequence {k}; fix the evaluator's metric_scale, or align by least squares (scale='lstsq')"
            )
        return est_scale
    return align_scale_lstsq(t_est, t_cmd)  # (B,)  scale == "lstsq"


def sequence_translation_error(
    t_est: Tensor, t_cmd: Tensor, *, scale: str = "none", est_scale: Tensor | None = None
) -> Tensor:
    """``T = mean_t ||s t^e_t - t_t||^2 + ||s t^e_T - t_T||^2`` over ``(B, T, 3)`` -> ``(B,)``.

    ``s`` is the alignment scale of :func:`translation_scale` (``scale`` / ``est_scale``); NaN inputs
    give NaN (no evidence).
    """
    s = translation_scale(t_est, t_cmd, scale=scale, est_scale=est_scale)  # (B,)
    e = s[:, None, None] * t_est - t_cmd  # (B, T, 3)  e^trans_t
    sq = e.square().sum(dim=-1)  # (B, T)
    return sq.mean(dim=1) + sq[:, -1]  # (B,)  T = -r_trans


def sequence_rotation_error(R_est: Tensor, R_cmd: Tensor) -> Tensor:
    """``R = sum_t angle(R^e_t R_t^T)`` over ``(B, T, 3, 3)`` -> ``(B,)``, radians; NaN inputs give NaN."""
    check_trajectories(R_est, R_cmd, (3, 3), "R")
    return so3_geodesic(R_est, R_cmd).sum(dim=1)  # (B,)  R = -r_rot


def _check_finite(x: Tensor, name: str) -> None:
    if not torch.isfinite(x).all():
        raise ValueError(f"{name} holds NaN or inf; drop the sequences the evaluator could not read first")


def _reduce(errors: Tensor, reduction: str) -> Tensor:
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    return errors.mean() if reduction == "mean" else errors


def _translation_error_update(t_est: Tensor, t_cmd: Tensor, scale: str, est_scale: Tensor | None) -> Tensor:
    """Per-sequence translation error ``(B,)`` of ``(B, T, 3)`` evaluated frames, all of them finite."""
    errors = sequence_translation_error(t_est, t_cmd, scale=scale, est_scale=est_scale)  # (B,)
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
    errors = sequence_rotation_error(R_est, R_cmd)  # (B,)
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
    """``T`` of :func:`sequence_translation_error` per sequence, averaged or ``(B,)``; refuses NaN and inf."""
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
