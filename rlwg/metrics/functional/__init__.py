"""Functional forms of the rlwg metrics (torchmetrics layout: ``_x_update`` checks, ``x()`` computes)."""

from rlwg.metrics.functional.dtri import dtri
from rlwg.metrics.functional.pose import rotation_error, translation_error
from rlwg.metrics.functional.video import video_quality

__all__ = ["dtri", "rotation_error", "translation_error", "video_quality"]
