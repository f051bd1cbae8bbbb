"""Rectified flow: ``x_t = (1 - t) x_0 + t eps``, data at ``t = 0``, noise at ``t = 1``.

The model predicts the velocity ``v = dx_t/dt = eps - x_0``; sampling integrates from ``t = 1`` to
``t = 0`` along ``timesteps(num_steps, shift)``.
"""

from __future__ import annotations

import torch

PAPER_NUM_STEPS = 35  # the paper's diffusion timesteps (appendix table): the sampler's default
CPU_NUM_STEPS = 10  # the CPU default: a GRPO iteration stays cheap on 2 cores
DEFAULT_SHIFT = 3.0  # the sampler's default timestep shift (shift_time)


def shift_time(t: torch.Tensor, shift: float) -> torch.Tensor:
    """SD3's resolution shift ``t' = s t / (1 + (s - 1) t)``; ``s > 1`` spends more steps at high noise."""
    return shift * t / (1.0 + (shift - 1.0) * t)


def timesteps(
    num_steps: int, shift: float = DEFAULT_SHIFT, *, device=None, dtype=torch.float32
) -> torch.Tensor:
    """``(num_steps + 1,)`` flow times from 1 down to 0 (both ends included)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if not shift > 0:
        raise ValueError(f"shift must be positive, got {shift}")
    t = torch.linspace(1.0, 0.0, num_steps + 1, device=device, dtype=torch.float64)
    return shift_time(t, shift).to(dtype)


def add_noise(x_0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``x_t = (1 - t) x_0 + t eps`` for latents ``(B, C, T', h, w)`` and per-frame times ``t (B, T')``."""
    t = t[:, None, :, None, None].to(x_0.dtype)  # (B, 1, T', 1, 1)
    return (1.0 - t) * x_0 + t * eps  # (B, C, T', h, w)


def velocity_target(x_0: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    return eps - x_0  # (B, C, T', h, w)
