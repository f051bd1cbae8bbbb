"""Table 2's pose errors as torchmetrics: ``TranslationError`` (metres) and ``RotationError`` (radians)."""

from __future__ import annotations

from torch import Tensor

from rlwg.metrics._base import SequenceMeanStd, check_device
from rlwg.metrics.functional.pose import _rotation_error_update, _translation_error_update, check_scale_mode


class TranslationError(SequenceMeanStd):
    """``T = -r_trans`` per sequence, averaged over sequences (lower is better).

    ``update(t_est, t_cmd, est_scale=None)`` with ``(B, T, 3)`` translations of the evaluated frames
    (frames 1..T-1 when frame 0 is the shared identity) and the evaluator's per-sequence metric scale
    ``(B,)`` where it has one. ``scale`` picks the alignment as in
    :func:`rlwg.metrics.functional.translation_scale`.
    """

    higher_is_better = False
    is_differentiable = True

    def __init__(self, scale: str = "evaluator", return_std: bool = False, **kwargs) -> None:
        super().__init__(return_std=return_std, **kwargs)
        check_scale_mode(scale, "TranslationError")
        self.scale = scale

    def update(self, t_est: Tensor, t_cmd: Tensor, est_scale: Tensor | None = None) -> None:
        check_device(self, t_est=t_est, t_cmd=t_cmd, est_scale=est_scale)
        self._accumulate(_translation_error_update(t_est, t_cmd, self.scale, est_scale))


class RotationError(SequenceMeanStd):
    """``R = -r_rot``, the summed geodesic angle per sequence (radians), averaged over sequences.

    ``update(R_est, R_cmd)`` with ``(B, T, 3, 3)`` rotations of the evaluated frames; both must be proper
    rotations (to ``atol``).
    """

    higher_is_better = False
    is_differentiable = True

    def __init__(self, atol: float = 1e-3, return_std: bool = False, **kwargs) -> None:
        super().__init__(return_std=return_std, **kwargs)
        self.atol = atol

    def update(self, R_est: Tensor, R_cmd: Tensor) -> None:
        check_device(self, R_est=R_est, R_cmd=R_cmd)
        self._accumulate(_rotation_error_update(R_est, R_cmd, self.atol))
