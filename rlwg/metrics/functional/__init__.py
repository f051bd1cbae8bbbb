"""The one functional core of the scores T, R, V and DTRI (torchmetrics layout: ``_x_update`` checks,
``x()`` computes).

``sequence_*`` and ``dtri_pair_ratios`` score each sequence (NaN where there is no evidence): the
rewards of ``rlwg.rewards`` are these with their sign, and the metric classes of ``rlwg.metrics``
accumulate them. ``translation_error``, ``rotation_error``, ``video_quality`` and ``dtri`` are Table 2's
metrics, which also refuse what a table cannot average (NaN, non-rotations, scores outside [0, 1]).
"""

from rlwg.metrics.functional.dtri import (
    dtri,
    dtri_pair_ratios,
    dtri_ratio,
    sequence_dtri,
)
from rlwg.metrics.functional.pose import (
    SCALE_MODES,
    check_scale_mode,
    rotation_error,
    sequence_rotation_error,
    sequence_translation_error,
    translation_error,
    translation_scale,
)
from rlwg.metrics.functional.video import check_quality_weights, sequence_video_quality, video_quality
from rlwg.ops.reference import check_dtri_options

__all__ = [
    "SCALE_MODES",
    "check_dtri_options",
    "check_quality_weights",
    "check_scale_mode",
    "dtri",
    "dtri_pair_ratios",
    "dtri_ratio",
    "rotation_error",
    "sequence_dtri",
    "sequence_rotation_error",
    "sequence_translation_error",
    "sequence_video_quality",
    "translation_error",
    "translation_scale",
    "video_quality",
]
