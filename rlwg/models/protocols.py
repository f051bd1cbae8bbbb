"""Plug-in points of the world-model stage (ARCHITECTURE.md, "rlwg.models").

A world model is the policy ``W_theta`` of the method (paper 3.1): it predicts the denoising target
of a noisy latent video at per-frame noise levels, given the clean latent of the context frame
``x_0`` and the commanded actions. An autoencoder maps pixel videos to that latent space and back
and is frozen in every stage.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Protocol, runtime_checkable

import torch
from torch import nn


def check_world_model_inputs(
    x_t: torch.Tensor,
    sigma: torch.Tensor,
    context_latent: torch.Tensor,
    actions: torch.Tensor,
    *,
    latent_channels: int,
    num_actions: int,
    action_dim: int,
) -> None:
    """The shapes every ``WorldModel.forward`` takes; a model adds its own (patch size, mask) checks."""
    if x_t.ndim != 5 or x_t.shape[1] != latent_channels:
        raise ValueError(
            f"x_t must be a latent video (B, {latent_channels}, T', h, w), got {tuple(x_t.shape)}"
        )
    B, C, Tl, h, w = x_t.shape
    if tuple(sigma.shape) != (B, Tl):
        raise ValueError(
            f"sigma must be (B, T') = {(B, Tl)} (one flow time per frame), got {tuple(sigma.shape)}"
        )
    if tuple(context_latent.shape) != (B, C, 1, h, w):
        raise ValueError(
            f"context_latent must be one latent frame (B, C, 1, h, w) = {(B, C, 1, h, w)}, "
            f"got {tuple(context_latent.shape)}"
        )
    if tuple(actions.shape) != (B, num_actions, action_dim):
        raise ValueError(
            f"actions must be (B, T-1, {action_dim}) = {(B, num_actions, action_dim)} for {Tl} latent "
            f"frames, got {tuple(actions.shape)}"
        )


class WorldModelModule(nn.Module, ABC):
    """The base of rlwg's world models (``ActionDiT``, ``CosmosActionWorldModel``): :meth:`forward` is the
    :class:`WorldModel` call. A subclass has ``latent_channels`` and ``action_dim`` and defines
    ``_check_inputs`` (:meth:`_check_shapes` and its own checks), :meth:`velocity`, ``latent_shape`` and
    ``trainable_modules``."""

    latent_channels: int
    action_dim: int

    prediction_type = "velocity"

    def forward(
        self,
        x_t: torch.Tensor,
        sigma: torch.Tensor,
        context_latent: torch.Tensor,
        actions: torch.Tensor,
        *,
        action_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The velocity ``(B, C, T', h, w)`` of the noisy latent video ``x_t (B, C, T', h, w)`` at flow times
        ``sigma (B, T')``, given the clean context latent ``(B, C, 1, h, w)`` and the actions
        ``(B, T-1, A)``; the inputs are checked first."""
        self._check_inputs(x_t, sigma, context_latent, actions, action_mask)
        return self.velocity(x_t, sigma, context_latent, actions, action_mask)

    def _check_shapes(self, x_t, sigma, context_latent, actions, *, num_actions: int) -> None:
        """:func:`check_world_model_inputs` with this model's ``latent_channels`` and ``action_dim``."""
        check_world_model_inputs(
            x_t, sigma, context_latent, actions,
            latent_channels=self.latent_channels, num_actions=num_actions, action_dim=self.action_dim,
        )  # fmt: skip

    @abstractmethod
    def _check_inputs(self, x_t, sigma, context_latent, actions, action_mask) -> None:
        """Raise, naming the input, unless the inputs of :meth:`forward` fit the model."""

    @abstractmethod
    def velocity(self, x_t, sigma, context_latent, actions, action_mask) -> torch.Tensor:
        """The model's velocity of checked inputs (those of :meth:`forward`)."""


@runtime_checkable
class WorldModel(Protocol):
    """Predicts the rectified-flow velocity ``v = eps - x_0`` of a noisy latent video.

    ``sigma`` holds the flow time ``t`` in ``[0, 1]`` of every latent frame; the context frames carry
    ``t = 0`` and are replaced by ``context_latent`` inside the model (frame replacement).
    ``action_mask`` ``(B,)`` bool, False where the actions are dropped (classifier-free guidance).
    """

    prediction_type: str

    # the call's one signature, (x_t, sigma, context_latent, actions, *, action_mask=None) -> velocity
    __call__ = WorldModelModule.forward

    def latent_shape(self, T: int, H: int, W: int) -> tuple[int, int, int, int]: ...

    def trainable_modules(self) -> list[nn.Module]: ...


@runtime_checkable
class Autoencoder(Protocol):
    """Frozen map between pixel videos ``(B, T, 3, H, W)`` in [0, 1] and latents ``(B, C, T', h, w)``."""

    def encode(self, video: torch.Tensor) -> torch.Tensor: ...

    def decode(self, latent: torch.Tensor) -> torch.Tensor: ...

    def latent_shape(self, T: int, H: int, W: int) -> tuple[int, int, int, int]: ...
