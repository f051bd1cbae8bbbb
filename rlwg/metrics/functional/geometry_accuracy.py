"""How well a 3D evaluator reads clips whose true geometry is known.

Per clip: the geodesic rotation error of the last frame (degrees), the last frame's position error
as a fraction of the path length (sum of the true per-frame displacements), the depth AbsRel over
pixels where both depths are valid (mean ``|D_e - D| / D``) with the coverage (fraction of truly valid
pixels the evaluator also calls valid), and DTRI of the evaluator's own depths and
poses over all consecutive pairs (docs/conventions.md, gamma 0.03): the inlier fraction its geometry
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
from rlwg.metrics.functional.dtri import sequence_dtri
from rlwg.ops import so3_geodesic
from rlwg.ops.reference import DTRI_DEFAULTS


def self_dtri(est: GeometryEstimate, gamma: float = DTRI_DEFAULTS["gamma"]) -> Tensor:
    """DTRI (the DTRI reward) of the estimate's own depths, poses and K: ``(B,)``, NaN where a pair has no
    valid pixel (no evidence)."""
    R_rel, t_rel = consecutive_relative_poses(est.R.float(), est.t.float())  # (B, T-1, 3, 3), (B, T-1, 3)
    return sequence_dtri(est.depth.float(), R_rel, t_rel, est.K.float(), gamma=gamma)  # (B,)


def geometry_errors(
    est: GeometryEstimate, batch: Mapping[str, Tensor], gamma: float = DTRI_DEFAULTS["gamma"]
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
    count = ok.sum((1, 2, 3))  # (B,)
    absrel = torch.where(
        count > 0, rel.sum((1, 2, 3)) / count.clamp_min(1), float("nan")
    )  # (B,) NaN: no evidence
    return {
        "rot_err_last_deg": rot,
        "trans_err_last_frac": trans,
        "depth_absrel": absrel,
        "depth_coverage": ok.sum((1, 2, 3)) / gt_ok.sum((1, 2, 3)).clamp_min(1),
        "dtri_self": self_dtri(est, gamma),
        "valid": est.valid.float(),
    }


def summarize(errors: Mapping[str, Tensor]) -> dict[str, float]:
    """Medians of the per-clip rotation and translation errors, means of AbsRel, DTRI and valid, each over the
    clips with evidence (a NaN clip, no valid pixel, is left out; ``depth_coverage`` says how many)."""
    median = {"rot_err_last_deg", "trans_err_last_frac"}
    return {k: float(v.nanmedian() if k in median else v.nanmean()) for k, v in errors.items()}
