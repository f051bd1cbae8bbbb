"""Keep a frozen evaluator on the CPU and bring it to the compute device only for its call.

The paper offloads its evaluators' parameters to CPU memory between uses when GPU memory is short
(appendix "Evaluators and Rewards"); the world model then keeps the GPU to itself between scoring.
"""

from __future__ import annotations

import torch
from torch import Tensor


class Offloadable:
    """Wraps an evaluator (anything with ``__call__(video)`` and ``.to(device)``).

    Each call moves the evaluator and the video to ``device``, evaluates, and, when ``offload`` is
    on, moves the evaluator back to ``offload_device`` (the result stays on ``device``). With
    ``offload=False`` the evaluator stays on ``device`` after its first call. The outputs are those of
    the wrapped evaluator on ``device``: moving parameters copies them exactly.
    """

    def __init__(
        self, evaluator, device: torch.device | str = "cuda", offload_device="cpu", offload: bool = True
    ):
        if not callable(evaluator) or not hasattr(evaluator, "to"):
            raise TypeError(
                f"Offloadable needs an evaluator with __call__ and .to(device), got {type(evaluator)}"
            )
        self.evaluator = evaluator
        self.device = torch.device(device)
        self.offload_device = torch.device(offload_device)
        self.offload = offload
        if offload:
            evaluator.to(self.offload_device)

    def __call__(self, video: Tensor):
        self.evaluator.to(self.device)
        try:
            return self.evaluator(video.to(self.device))
        finally:
            if self.offload:
                self.evaluator.to(self.offload_device)


def call_evaluator(evaluator, video: Tensor, offload: bool):
    """``evaluator(video)``; ``None`` for no evaluator. With ``offload`` the evaluator is moved to
    ``video``'s device for the call and back to the CPU after it."""
    if evaluator is None:
        return None
    if not offload:
        return evaluator(video)
    evaluator.to(video.device)
    try:
        return evaluator(video)
    finally:
        evaluator.to("cpu")
