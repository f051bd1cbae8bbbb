"""A ring buffer of training clips kept on the training device, so that each rendered clip is trained on
several times (under fresh augmentations) while the renderers catch up."""

from __future__ import annotations

import torch
from torch import Tensor


class ClipReplay:
    """The last ``size`` clips written, each a dict of tensors with a leading clip dimension.

    The first :meth:`add` fixes the keys, per-clip shapes and device; ``frames`` are stored in fp16
    (half the memory), every other key in its own dtype. :meth:`sample` draws clips uniformly with
    replacement from those held, returned in fp32.
    """

    STORED_DTYPES = {"frames": torch.float16}

    def __init__(self, size: int):
        if size < 1:
            raise ValueError(f"ClipReplay needs size >= 1, got {size}")
        self.size = size
        self.data: dict[str, Tensor] | None = None
        self.filled = 0  # clips held, at most size
        self._next = 0  # the slot the next clip goes to

    def __len__(self) -> int:
        return self.filled

    def add(self, clips: dict[str, Tensor]) -> None:
        """Write ``clips`` (``B`` of them) over the oldest ones."""
        B = next(iter(clips.values())).shape[0]
        if self.data is None:
            self.data = {
                k: v.new_empty((self.size, *v.shape[1:]), dtype=self.STORED_DTYPES.get(k, v.dtype))
                for k, v in clips.items()
            }
        device = next(iter(self.data.values())).device
        idx = (torch.arange(B, device=device) + self._next) % self.size  # (B,)
        for k, v in clips.items():
            self.data[k][idx] = v.to(self.data[k].dtype)
        self._next = (self._next + B) % self.size
        self.filled = min(self.filled + B, self.size)

    def sample(self, n: int) -> dict[str, Tensor]:
        """``n`` clips drawn uniformly (with replacement) from those held, in fp32."""
        if self.data is None:
            raise RuntimeError("ClipReplay.sample before any add: the buffer is empty")
        device = next(iter(self.data.values())).device
        idx = torch.randint(0, self.filled, (n,), device=device)  # (n,)
        return {k: v[idx].float() for k, v in self.data.items()}
