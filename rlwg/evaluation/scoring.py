"""Score rollouts with the frozen evaluators and the training's own reward code, plus the true-render metrics.

T, R, V and DTRI (DTRI stored as a fraction, shown in %) are ``rlwg.rewards.metric_scores``, the one
scoring GRPO's validation uses too. Where the true render of the commanded trajectory is known, PSNR and
SSIM against it are added.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from rlwg.evaluation.image_metrics import video_psnr_ssim
from rlwg.evaluators.protocols import GeometryEvaluator, VideoEvaluator
from rlwg.rewards.registry import Evaluation, RewardSet
from rlwg.rewards.scores import metric_scores


@dataclass(frozen=True)
class _Video:
    """The part of a sampler ``Trajectory`` the rewards read."""

    video: torch.Tensor  # (N, T, 3, H, W)


@torch.no_grad()
def score_rollouts(
    video: torch.Tensor,
    batch: Mapping[str, Any],
    rollouts: int,
    geometry_evaluator: GeometryEvaluator,
    video_evaluator: VideoEvaluator,
    rewards: RewardSet,
) -> dict[str, torch.Tensor]:
    """Per-rollout metrics of ``video (B * K, T, 3, H, W)`` generated from ``batch`` (B sequences).

    Returns ``T, R, V, DTRI, psnr, ssim (N,)`` (NaN where the evaluator could not read a rollout, and for
    PSNR/SSIM where no true render exists), ``valid (N,)`` and ``t_est (N, T, 3)``, the evaluator's
    positions at the scale the translation reward used, for the trajectory plot.
    """
    N = video.shape[0]
    B = batch["frames"].shape[0]
    if N != B * rollouts:
        raise ValueError(f"got {N} rollouts for {B} sequences x {rollouts} rollouts each")
    if hasattr(geometry_evaluator, "bind"):
        geometry_evaluator.bind(batch)  # the oracle evaluator reads the true geometry of this batch
    geometry = geometry_evaluator(video)
    scores = video_evaluator(video)
    context = {k: batch[k] for k in ("actions", "R", "t", "K") if k in batch}
    metrics = metric_scores(_Video(video), context, Evaluation(geometry=geometry, video=scores), rewards)
    out = {metric: value.detach().double().cpu() for metric, value in metrics.items()}  # (N,) each

    truth = batch["frames"].repeat_interleave(rollouts, dim=0)  # (N, T, 3, H, W)
    has_truth = torch.as_tensor(batch["has_truth"]).bool().repeat_interleave(rollouts)  # (N,)
    psnr, ssim = video_psnr_ssim(video.float().cpu(), truth.float().cpu())  # (N,), (N,)
    nan = torch.full((N,), float("nan"), dtype=torch.float64)
    out["psnr"] = torch.where(has_truth, psnr.double(), nan)
    out["ssim"] = torch.where(has_truth, ssim.double(), nan)

    scale = getattr(rewards["trans"], "scale", "none")
    t_est = geometry.t.detach().double().cpu()  # (N, T, 3)
    if scale == "evaluator" and geometry.metric_scale is not None:
        t_est = t_est * geometry.metric_scale.detach().double().cpu()[:, None, None]
    out["t_est"] = t_est
    out["valid"] = geometry.valid.detach().cpu()
    return out
