"""Video quality ``V = r_v`` as a torchmetric."""

from __future__ import annotations

from torch import Tensor

from rlwg.metrics._base import SequenceMeanStd, check_device
from rlwg.metrics.functional.video import _video_quality_update, check_quality_weights


class VideoQuality(SequenceMeanStd):
    """Mean of ``r_v = alpha s_vis + beta s_mot`` over sequences; ``update(s_vis, s_mot)`` each ``(B,)``."""

    higher_is_better = True
    is_differentiable = True
    plot_lower_bound = 0.0
    plot_upper_bound = 1.0

    def __init__(self, alpha: float = 0.5, beta: float = 0.5, return_std: bool = False, **kwargs) -> None:
        super().__init__(return_std=return_std, **kwargs)
        check_quality_weights(alpha, beta, "VideoQuality")
        self.alpha, self.beta = alpha, beta

    def update(self, s_vis: Tensor, s_mot: Tensor) -> None:
        check_device(self, s_vis=s_vis, s_mot=s_mot)
        self._accumulate(_video_quality_update(s_vis, s_mot, self.alpha, self.beta))
