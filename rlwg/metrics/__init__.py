"""torchmetrics for the paper's evaluation (Table 2): ``DTRI``, ``TranslationError``, ``RotationError``,
``VideoQuality``; their functional forms live in ``rlwg.metrics.functional``."""

from rlwg.metrics import functional
from rlwg.metrics.dtri import DTRI
from rlwg.metrics.pose import RotationError, TranslationError
from rlwg.metrics.video import VideoQuality

__all__ = ["DTRI", "RotationError", "TranslationError", "VideoQuality", "functional"]
