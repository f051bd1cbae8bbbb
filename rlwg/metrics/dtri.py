"""Depth temporal reprojection inliers (DTRI) as a torchmetric, higher is better, in [0, 1]."""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from rlwg.metrics._base import check_device
from rlwg.metrics.functional.dtri import _dtri_compute, _dtri_update, dtri_ratio
from rlwg.ops.reference import DTRI_DEFAULTS, check_dtri_options


class DTRI(Metric):
    """Inlier ratio of depth reprojected between frame pairs (docs/conventions.md, DTRI).

    ``update(depth_src, depth_tgt, R, t, K_src, K_tgt)`` takes ``N`` pairs: depths ``(N, H, W)``, the
    transform ``X_tgt = R X_src + t`` (``(N, 3, 3)``, ``(N, 3)``) and intrinsics ``(3, 3)`` or ``(N, 3, 3)``.
    By default the inlier and valid pixel counts are summed (across processes too) and ``compute()``
    is their ratio; ``per_pair=True`` keeps each pair's ratio and returns their mean, the paper's
    ``r_dtr = mean_t DTRI_t``. No evidence is NaN, as for the pose metrics: ``compute()`` before any
    pair, with no valid pixel pooled, or (``per_pair``) with a pair of no valid pixel. A pair whose pose or
    intrinsics hold NaN or inf, or a focal length <= 0, is refused (``ValueError``).
    """

    higher_is_better = True
    is_differentiable = False
    full_state_update = False
    plot_lower_bound = 0.0
    plot_upper_bound = 1.0

    def __init__(
        self,
        gamma: float = DTRI_DEFAULTS["gamma"],
        min_depth: float = DTRI_DEFAULTS["min_depth"],
        sampling: str = DTRI_DEFAULTS["sampling"],
        per_pair: bool = False,
        **kwargs,
    ) -> None:
        super().__init__(**kwargs)
        check_dtri_options(gamma, min_depth, sampling, "DTRI")
        self.gamma, self.min_depth, self.sampling, self.per_pair = gamma, min_depth, sampling, per_pair
        if per_pair:
            self.add_state("ratios", default=[], dist_reduce_fx="cat")
        else:
            self.add_state("inliers", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
            self.add_state("valid", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self, depth_src: Tensor, depth_tgt: Tensor, R: Tensor, t: Tensor, K_src: Tensor, K_tgt: Tensor
    ) -> None:
        check_device(self, depth_src=depth_src, depth_tgt=depth_tgt, R=R, t=t, K_src=K_src, K_tgt=K_tgt)
        options = dict(gamma=self.gamma, min_depth=self.min_depth, sampling=self.sampling, who="DTRI")
        inliers, valid, _ = _dtri_update(depth_src, depth_tgt, R, t, K_src, K_tgt, **options)  # (N,), (N,)
        if self.per_pair:
            self.ratios.append(dtri_ratio(inliers, valid))
        else:
            self.inliers += inliers.sum()
            self.valid += valid.sum()

    def compute(self) -> Tensor:
        if not self.per_pair:
            return _dtri_compute(self.inliers, self.valid)
        ratios = dim_zero_cat(self.ratios) if len(self.ratios) else torch.zeros(0, device=self.device)
        return ratios.mean().float() if ratios.numel() else torch.tensor(float("nan"), device=self.device)
