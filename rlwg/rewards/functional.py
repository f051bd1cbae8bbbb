"""The verifiable rewards of paper section 3.2 as pure functions, each returning ``(B,)``.

Each reward is its score of the functional core ``rlwg.metrics.functional`` with the sign that makes
it higher-is-better: ``r_trans = -T``, ``r_rot = -R``, ``r_dtr = DTRI`` and ``r_v = V``; the arithmetic
and the input checks live there. The pose rewards take the *evaluated* frames ``t in T`` as given: a
caller holding full sequences whose frame 0 is the shared identity (the evaluator's poses are relative
to frame 0) passes ``[:, 1:]``, as the registry's rewards do. DTRI takes the full video, context frame
included, and scores its consecutive pairs.

"No evidence" is NaN everywhere: a DTRI ratio over no valid pixel is NaN, and a mean over pairs keeps
it (``r_dtr`` of a rollout with a pair of no valid pixel is NaN), as the pose rewards are NaN for a
rollout the evaluator could not read. The group advantage treats a NaN reward as an invalid rollout.
"""

from __future__ import annotations

from torch import Tensor

from rlwg.metrics.functional.dtri import dtri_pair_ratios, dtri_ratio, sequence_dtri
from rlwg.metrics.functional.pose import (
    SCALE_MODES,
    sequence_rotation_error,
    sequence_translation_error,
    translation_scale,
)
from rlwg.metrics.functional.video import sequence_video_quality

__all__ = [
    "SCALE_MODES",
    "dtri_pair_ratios",
    "dtri_ratio",
    "dtri_reward",
    "rotation_reward",
    "translation_reward",
    "translation_scale",
    "video_quality_reward",
]


def translation_reward(
    t_est: Tensor, t_cmd: Tensor, *, scale: str = "none", est_scale: Tensor | None = None
) -> Tensor:
    """``r_trans = -(mean_t ||s t^e_t - t_t||^2 + ||s t^e_T - t_T||^2)`` over ``(B, T, 3)`` -> ``(B,)``.

    ``s`` is the alignment scale of :func:`translation_scale` (``scale`` / ``est_scale``).
    """
    return -sequence_translation_error(t_est, t_cmd, scale=scale, est_scale=est_scale)  # (B,)  r_trans


def rotation_reward(R_est: Tensor, R_cmd: Tensor) -> Tensor:
    """``r_rot = -sum_t angle(R^e_t R_t^T)`` over ``(B, T, 3, 3)`` -> ``(B,)``, radians."""
    return -sequence_rotation_error(R_est, R_cmd)  # (B,)  r_rot


# DTRI and V are higher-is-better scores already: the reward is the score itself.
dtri_reward = sequence_dtri
video_quality_reward = sequence_video_quality
