"""Video quality ``V = r_v = alpha s_vis + beta s_mot`` (paper 3.2 (4)): the one home of its score."""

from __future__ import annotations

from torch import Tensor

from rlwg.metrics.functional._checks import check_float
from rlwg.metrics.functional.pose import _reduce


def check_quality_weights(alpha: float, beta: float, who: str) -> None:
    """Raise a ValueError naming ``who`` unless both weights of ``r_v`` are ``>= 0``."""
    if alpha < 0 or beta < 0:
        raise ValueError(
            f"{who} alpha and beta weigh a convex combination, so must be >= 0; got {alpha}, {beta}"
        )


def sequence_video_quality(s_vis: Tensor, s_mot: Tensor, alpha: float = 0.5, beta: float = 0.5) -> Tensor:
    """``r_v = alpha s_vis + beta s_mot`` from sequence-level scores ``(B,)`` -> ``(B,)``."""
    check_float(s_vis, "s_vis", "(B,)")
    check_float(s_mot, "s_mot", "(B,)")
    if s_vis.ndim != 1 or s_vis.shape != s_mot.shape:
        raise ValueError(
            f"s_vis and s_mot must both have shape (B,), got {tuple(s_vis.shape)} and {tuple(s_mot.shape)}"
        )
    check_quality_weights(alpha, beta, "video quality")
    return alpha * s_vis + beta * s_mot  # (B,)  r_v


def _video_quality_update(s_vis: Tensor, s_mot: Tensor, alpha: float, beta: float) -> Tensor:
    """Per-sequence ``r_v (B,)`` after checking both scores lie in [0, 1]."""
    r = sequence_video_quality(s_vis, s_mot, alpha, beta)  # (B,)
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
