"""torchmetrics for the paper's evaluation (Table 2): ``DTRI``, ``TranslationError``, ``RotationError``,
``VideoQuality``; their functional forms live in ``rlwg.metrics.functional``. ``METRICS`` names them as the
tables do; each class's ``higher_is_better`` is the one statement of which way its score points."""

from rlwg.metrics import functional
from rlwg.metrics.dtri import DTRI
from rlwg.metrics.pose import RotationError, TranslationError
from rlwg.metrics.video import VideoQuality

METRICS = {"T": TranslationError, "R": RotationError, "V": VideoQuality, "DTRI": DTRI}
"""The paper's metrics by their tables' names."""

__all__ = ["DTRI", "METRICS", "RotationError", "TranslationError", "VideoQuality", "functional"]
