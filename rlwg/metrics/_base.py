"""The shared shape of the per-sequence metrics: running float64 sums for mean and std, and a device check."""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

from rlwg.metrics.functional.pose import _mean_std_compute


def check_device(metric: Metric, **tensors: Tensor | None) -> None:
    """Raise unless every given tensor lives on the metric's device."""
    for name, x in tensors.items():
        if x is not None and isinstance(x, Tensor) and x.device != metric.device:
            raise ValueError(
                f"{type(metric).__name__}.update got {name} on {x.device} but the metric's state is on "
                f"{metric.device}; move the metric with .to({x.device}) or the inputs to {metric.device}"
            )


class SequenceMeanStd(Metric):
    """Mean (and, with ``return_std=True``, population std) of a per-sequence value over all sequences seen.

    ``compute()`` returns the mean as a 0-dim tensor (so ``self.log(name, metric)`` works), or
    ``{"mean": ..., "std": ...}`` with ``return_std=True`` (Table 2 reports mean +- std). Sums of the
    value and its square are kept in float64 and summed across processes.
    """

    full_state_update = False

    def __init__(self, return_std: bool = False, **kwargs) -> None:
        super().__init__(**kwargs)
        if not isinstance(return_std, bool):
            raise ValueError(f"return_std must be a bool, got {return_std!r}")
        self.return_std = return_std
        self.add_state("total", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("total_sq", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def _accumulate(self, values: Tensor) -> None:
        v = values.to(torch.float64)  # (B,)
        self.total += v.sum()
        self.total_sq += v.square().sum()
        self.count += v.numel()

    def compute(self) -> Tensor | dict[str, Tensor]:
        mean, std = _mean_std_compute(self.total, self.total_sq, self.count)
        return {"mean": mean, "std": std} if self.return_std else mean
