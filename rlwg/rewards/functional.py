"""The verifiable rewards of paper section 3.2 as pure functions, each returning ``(B,)``.

Every reward is higher-is-better. The pose rewards take the *evaluated* frames ``t in T`` as given:
a caller holding full sequences whose frame 0 is the shared identity (the evaluator's poses are
relative to frame 0) passes ``[:, 1:]``, as the registry's rewards do. DTRI takes the full video,
context frame included, and scores its consecutive pairs.

"No evidence" is NaN everywhere: a DTRI ratio over no valid pixel is NaN, and a mean over pairs keeps
it (``r_dtr`` of a rollout with a pair of no valid pixel is NaN), as the pose rewards are NaN for a
rollout the evaluator could not read. The group advantage treats a NaN reward as an invalid rollout.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rlwg.geometry import align_scale_lstsq
from rlwg.ops import dtri_counts, so3_geodesic

SCALE_MODES = ("none", "evaluator", "lstsq")


def _check_float(x: Tensor, name: str, shape_hint: str) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor {shape_hint}, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating tensor {shape_hint}, got dtype {x.dtype}")


def _check_trajectories(est: Tensor, cmd: Tensor, tail: tuple[int, ...], what: str) -> None:
    hint = f"(B, T, {', '.join(map(str, tail))})"
    _check_float(est, f"{what}_est", hint)
    _check_float(cmd, f"{what}_cmd", hint)
    if est.ndim != 2 + len(tail) or tuple(est.shape[2:]) != tail or est.shape[1] == 0:
        raise ValueError(f"{what}_est must have shape {hint} with T >= 1, got {tuple(est.shape)}")
    if est.shape != cmd.shape:
        raise ValueError(f"{what}_est {tuple(est.shape)} and {what}_cmd {tuple(cmd.shape)} differ in shape")
    if est.device != cmd.device:
        raise ValueError(f"{what}_est is on {est.device} but {what}_cmd on {cmd.device}; use one device")


def translation_scale(
    t_est: Tensor, t_cmd: Tensor, *, scale: str = "none", est_scale: Tensor | None = None
) -> Tensor:
    """The factor ``s (B,)`` that ``translation_reward`` multiplies ``t_est`` by before comparing.

    ``"none"``: 1 (the evaluator is metric). ``"evaluator"``: the evaluator's own metric scale
    ``est_scale (B,)`` (``None`` means already metric, so 1), each value > 0 or NaN (no scale read: the
    reward is NaN, an invalid rollout); zero, negative or infinite scales raise. ``"lstsq"``: the
    closed-form least-squares scale of ``t_est`` against the command, ``argmin_s sum_t ||s t^e_t - t_t||^2``
    (0 for an estimate with no motion, which carries no scale).
    """
    _check_trajectories(t_est, t_cmd, (3,), "t")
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
    if scale == "lstsq":
        return align_scale_lstsq(t_est, t_cmd)  # (B,)
    raise ValueError(f"scale must be one of {SCALE_MODES}, got {scale!r}")


def translation_reward(
    t_est: Tensor, t_cmd: Tensor, *, scale: str = "none", est_scale: Tensor | None = None
) -> Tensor:
    """``r_trans = -(mean_t ||s t^e_t - t_t||^2 + ||s t^e_T - t_T||^2)`` over ``(B, T, 3)`` -> ``(B,)``.

    ``s`` is the alignment scale of :func:`translation_scale` (``scale`` / ``est_scale``).
    """
    s = translation_scale(t_est, t_cmd, scale=scale, est_scale=est_scale)  # (B,)
    e = s[:, None, None] * t_est - t_cmd  # (B, T, 3)  e^trans_t
    sq = e.square().sum(dim=-1)  # (B, T)
    return -(sq.mean(dim=1) + sq[:, -1])  # (B,)  r_trans


def rotation_reward(R_est: Tensor, R_cmd: Tensor) -> Tensor:
    """``r_rot = -sum_t angle(R^e_t R_t^T)`` over ``(B, T, 3, 3)`` -> ``(B,)``, radians."""
    _check_trajectories(R_est, R_cmd, (3, 3), "R")
    return -so3_geodesic(R_est, R_cmd).sum(dim=1)  # (B,)  r_rot


def dtri_ratio(inliers: Tensor, valid: Tensor) -> Tensor:
    """``DTRI_t = inliers / valid`` of counted pairs, float64, NaN where no pixel is valid (no evidence)."""
    ratio = inliers.to(torch.float64) / valid.clamp_min(1).to(torch.float64)  # (N,)
    return torch.where(valid > 0, ratio, torch.full_like(ratio, float("nan")))  # (N,)


def dtri_pair_ratios(
    depth: Tensor,
    R_rel: Tensor,
    t_rel: Tensor,
    K: Tensor,
    *,
    gamma: float = 0.03,
    min_depth: float = 1e-3,
    sampling: str = "nearest",
) -> Tensor:
    """``DTRI_t = inliers / valid`` of each consecutive pair ``(t, t+1)``: ``(B, T-1)``, NaN if none is valid.

    ``depth (B, T, H, W)`` z-depth; ``R_rel (B, T-1, 3, 3)``, ``t_rel (B, T-1, 3)`` carry camera-t points
    into camera t+1 (``X_{t+1} = R_rel X_t + t_rel``); ``K`` is ``(B, T, 3, 3)`` per frame or ``(B, 3, 3)``
    / ``(3, 3)`` shared by all frames.
    """
    _check_float(depth, "depth", "(B, T, H, W)")
    if depth.ndim != 4 or depth.shape[1] < 2:
        raise ValueError(f"depth must have shape (B, T, H, W) with T >= 2, got {tuple(depth.shape)}")
    B, T, H, W = depth.shape
    P = T - 1
    if tuple(R_rel.shape) != (B, P, 3, 3) or tuple(t_rel.shape) != (B, P, 3):
        raise ValueError(
            f"for depth {tuple(depth.shape)} the pair poses must be R_rel ({B}, {P}, 3, 3) and "
            f"t_rel ({B}, {P}, 3), "
            f"got {tuple(R_rel.shape)} and {tuple(t_rel.shape)}"
        )
    if K.shape == (3, 3):
        K = K.expand(B, T, 3, 3)
    elif K.shape == (B, 3, 3):
        K = K[:, None].expand(B, T, 3, 3)
    elif K.shape != (B, T, 3, 3):
        raise ValueError(f"K must have shape (3, 3), ({B}, 3, 3) or ({B}, {T}, 3, 3), got {tuple(K.shape)}")
    if not gamma > 0:
        raise ValueError(f"gamma must be > 0 (a relative depth tolerance such as 0.03), got {gamma}")
    dtype = depth.dtype
    inliers, valid = dtri_counts(
        depth[:, :-1].reshape(B * P, H, W),  # (B*P, H, W)
        depth[:, 1:].reshape(B * P, H, W),  # (B*P, H, W)
        R_rel.to(dtype).reshape(B * P, 3, 3),
        t_rel.to(dtype).reshape(B * P, 3),
        K[:, :-1].to(dtype).reshape(B * P, 3, 3),
        K[:, 1:].to(dtype).reshape(B * P, 3, 3),
        gamma=gamma,
        min_depth=min_depth,
        sampling=sampling,
    )  # (B*P,), (B*P,)
    return dtri_ratio(inliers, valid).to(dtype).reshape(B, P)  # (B, P)  DTRI_t


def dtri_reward(
    depth: Tensor,
    R_rel: Tensor,
    t_rel: Tensor,
    K: Tensor,
    *,
    gamma: float = 0.03,
    min_depth: float = 1e-3,
    sampling: str = "nearest",
) -> Tensor:
    """``r_dtr = mean_t DTRI_t`` over the consecutive pairs of ``depth (B, T, H, W)`` -> ``(B,)``.

    Arguments as :func:`dtri_pair_ratios`; NaN for a sequence with a pair of no valid pixel.
    """
    ratios = dtri_pair_ratios(depth, R_rel, t_rel, K, gamma=gamma, min_depth=min_depth, sampling=sampling)
    return ratios.mean(dim=1)  # (B,)  r_dtr


def video_quality_reward(s_vis: Tensor, s_mot: Tensor, alpha: float = 0.5, beta: float = 0.5) -> Tensor:
    """``r_v = alpha s_vis + beta s_mot`` from sequence-level scores ``(B,)`` -> ``(B,)``."""
    _check_float(s_vis, "s_vis", "(B,)")
    _check_float(s_mot, "s_mot", "(B,)")
    if s_vis.ndim != 1 or s_vis.shape != s_mot.shape:
        raise ValueError(
            f"s_vis and s_mot must both have shape (B,), got {tuple(s_vis.shape)} and {tuple(s_mot.shape)}"
        )
    if alpha < 0 or beta < 0:
        raise ValueError(f"alpha and beta weigh a convex combination, so must be >= 0; got {alpha}, {beta}")
    return alpha * s_vis + beta * s_mot  # (B,)  r_v
