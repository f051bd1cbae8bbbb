"""Video quality ``V = r_v = alpha s_vis + beta s_mot`` (paper 3.2 (4))."""

from __future__ import annotations

from torch import Tensor

from rlwg.metrics.functional.pose import _reduce
from rlwg.rewards.functional import video_quality_reward


def _video_quality_update(s_vis: Tensor, s_mot: Tensor, alpha: float, beta: float) -> Tensor:
    """Per-sequence ``r_v (B,)`` after checking both scores lie in [0, 1]."""
    r = video_quality_reward(s_vis, s_mot, alpha, beta)  # (B,)
    for name, s in (("s_vis", s_vis), ("s_mot", s_mot)):
        if not ((s >= 0) & (s <= 1)).all():
            raise ValueError(
                f"{name} must lie in [0, 1] (a video evaluator's score), got min {s.min()} max {s.max()}"
            )
    return r


def video_quality(
    s_vis: Tensor, s_mot: Tensor, *, alpha: float = 0.5, beta: float = 0.5, reduction: str = "mean"
) -> Tensor:
    """``r_v`` of ``(B,)`` scores, averaged (``"mean"``) or per sequence (``"none"``)."""
    return _reduce(_video_quality_update(s_vis, s_mot, alpha, beta), reduction)
