"""The embedded default autoencoder: pixel space itself, scaled to [-1, 1]."""

from __future__ import annotations

import torch
from torch import nn


class PixelAutoencoder(nn.Module):
    """Identity autoencoder: latent ``(B, 3, T, H, W) = 2 * video - 1``.

    It has no parameters, so it is frozen by construction; the Cosmos issue adds the Wan VAE
    behind the same ``Autoencoder`` protocol.
    """

    latent_channels = 3
    spatial_compression = 1
    temporal_compression = 1

    def encode(self, video: torch.Tensor) -> torch.Tensor:
        if video.ndim != 5 or video.shape[2] != 3:
            raise ValueError(f"expected a pixel video (B, T, 3, H, W), got shape {tuple(video.shape)}")
        return video.permute(0, 2, 1, 3, 4) * 2.0 - 1.0  # (B, 3, T, H, W)

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        if latent.ndim != 5 or latent.shape[1] != 3:
            raise ValueError(f"expected a latent video (B, 3, T, H, W), got shape {tuple(latent.shape)}")
        # The clamp keeps decoded rollouts in the pixel contract's [0, 1] for the evaluators.
        return ((latent.permute(0, 2, 1, 3, 4) + 1.0) / 2.0).clamp(0.0, 1.0)  # (B, T, 3, H, W)

    def latent_shape(self, T: int, H: int, W: int) -> tuple[int, int, int, int]:
        return (3, T, H, W)
