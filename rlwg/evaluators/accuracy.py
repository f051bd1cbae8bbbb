"""How well a 3D evaluator reads clips whose true geometry is known (the issue-7 acceptance figures).

Per clip: the geodesic rotation error of the last frame (degrees), the last frame's position error
as a fraction of the path length (sum of the true per-frame displacements), the depth AbsRel over
pixels where both depths are valid (mean ``|D_e - D| / D``) with the coverage (fraction of truly valid
pixels the evaluator also calls valid), and DTRI of the evaluator's own depths and
poses over all consecutive pairs (CONVENTIONS.md, gamma 0.03): the inlier fraction its geometry
predicts for itself, which is only high when its depths and poses agree with each other.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor

from rlwg.evaluators.protocols import GeometryEstimate
from rlwg.geometry import consecutive_relative_poses
from rlwg.ops import dtri_counts, so3_geodesic


def self_dtri(est: GeometryEstimate, gamma: float = 0.03) -> Tensor:
    """Mean over consecutive pairs of DTRI with the estimate's own depths, poses and K: ``(B,)``."""
    B, T, H, W = est.depth.shape
    R_rel, t_rel = consecutive_relative_poses(est.R, est.t)  # (B, T-1, 3, 3), (B, T-1, 3)
    inl, val = dtri_counts(
        est.depth[:, :-1].reshape(-1, H, W).float(),
        est.depth[:, 1:].reshape(-1, H, W).float(),
        R_rel.reshape(-1, 3, 3).float(),
        t_rel.reshape(-1, 3).float(),
        est.K[:, :-1].reshape(-1, 3, 3).float(),
        est.K[:, 1:].reshape(-1, 3, 3).float(),
        gamma=gamma,
    )  # (B(T-1),) each
    ratio = torch.where(
        val > 0, inl.double() / val.clamp_min(1).double(), torch.zeros_like(val, dtype=torch.double)
    )
    return ratio.view(B, T - 1).mean(1).float()


def geometry_errors(
    est: GeometryEstimate, batch: Mapping[str, Tensor], gamma: float = 0.03
) -> dict[str, Tensor]:
    """Per-clip errors ``(B,)`` of ``est`` against a sequence batch (keys ``R``, ``t``, ``depth``)."""
    R, t, depth = (batch[k].to(est.R.device, torch.float32) for k in ("R", "t", "depth"))
    rot = so3_geodesic(est.R[:, -1].float(), R[:, -1]) * (180 / math.pi)  # (B,)
    path = (t[:, 1:] - t[:, :-1]).norm(dim=-1).sum(1).clamp_min(1e-6)  # (B,)
    trans = (est.t[:, -1].float() - t[:, -1]).norm(dim=-1) / path  # (B,)
    d_est = est.depth.float()
    if d_est.shape[-2:] != depth.shape[-2:]:
        d_est = F.interpolate(d_est, size=depth.shape[-2:], mode="nearest")  # (B, T, H, W)
    gt_ok = depth.isfinite() & (depth > 0)  # (B, T, H, W)
    ok = gt_ok & d_est.isfinite() & (d_est > 0)  # (B, T, H, W)
    rel = torch.where(
        ok, (d_est - depth).abs() / depth.clamp_min(1e-6), torch.zeros_like(depth)
    )  # (B, T, H, W)
    absrel = rel.sum((1, 2, 3)) / ok.sum((1, 2, 3)).clamp_min(1)  # (B,)
    return {
        "rot_err_last_deg": rot,
        "trans_err_last_frac": trans,
        "depth_absrel": absrel,
        "depth_coverage": ok.sum((1, 2, 3)) / gt_ok.sum((1, 2, 3)).clamp_min(1),
        "dtri_self": self_dtri(est, gamma),
        "valid": est.valid.float(),
    }


def summarize(errors: Mapping[str, Tensor]) -> dict[str, float]:
    """Medians of the per-clip rotation and translation errors, means of AbsRel, DTRI and valid."""
    median = {"rot_err_last_deg", "trans_err_last_frac"}
    return {k: float(v.median() if k in median else v.mean()) for k, v in errors.items()}
