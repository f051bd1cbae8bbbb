"""Plug-in points of the world-model stage (ARCHITECTURE.md, "rlwg.models").

A world model is the policy ``W_theta`` of the method (paper 3.1): it predicts the denoising target
of a noisy latent video at per-frame noise levels, given the clean latent of the context frame
``x_0`` and the commanded actions. An autoencoder maps pixel videos to that latent space and back
and is frozen in every stage.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from torch import nn


@runtime_checkable
class WorldModel(Protocol):
    """Predicts the rectified-flow velocity ``v = eps - x_0`` of a noisy latent video.

    ``sigma`` holds the flow time ``t`` in ``[0, 1]`` of every latent frame; the context frames carry
    ``t = 0`` and are replaced by ``context_latent`` inside the model (frame replacement).
    ``action_mask`` ``(B,)`` bool, False where the actions are dropped (classifier-free guidance).
    """

    prediction_type: str

    def __call__(
        self,
        x_t: torch.Tensor,
        sigma: torch.Tensor,
        context_latent: torch.Tensor,
        actions: torch.Tensor,
        *,
        action_mask: torch.Tensor | None = None,
    ) -> torch.Tensor: ...

    def latent_shape(self, T: int, H: int, W: int) -> tuple[int, int, int, int]: ...

    def trainable_modules(self) -> list[nn.Module]: ...


@runtime_checkable
class Autoencoder(Protocol):
    """Frozen map between pixel videos ``(B, T, 3, H, W)`` in [0, 1] and latents ``(B, C, T', h, w)``."""

    def encode(self, video: torch.Tensor) -> torch.Tensor: ...

    def decode(self, latent: torch.Tensor) -> torch.Tensor: ...

    def latent_shape(self, T: int, H: int, W: int) -> tuple[int, int, int, int]: ...
