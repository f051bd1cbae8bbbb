"""ProxyVideoQuality: a weight-free stand-in for the video evaluator V (paper eq. for r_v).

This is a PROXY, NOT VideoAlign. It reads simple image statistics, has no notion of content or
realism, and exists so that the video-quality reward keeps doing its job from the paper, a
stabiliser against the drift of GRPO rollouts towards noise, without downloading any weights.
Use ``VideoAlignEvaluator`` for the paper's evaluator.

Visual quality compares each generated frame (1..T-1) with the context frame ``x_0``:
sharpness lost (noise-compensated gradient energy), noise gained (Immerkaer's estimator) and colour
statistics moved (per-channel mean and standard deviation). Motion quality reads temporal
smoothness: flicker (second differences of each frame's mean colour) and the jerkiness and level of
frame-to-frame differences. Each penalty is a non-negative number, 0 for a clip as clean as its
context; a score is ``exp(-penalty)`` averaged over frames, so it lies in (0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from rlwg.evaluators.protocols import VideoScores, check_video

_IMMERKAER = torch.tensor([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]])


def noise_sigma(gray: Tensor) -> Tensor:
    """Immerkaer (1996) fast noise estimate: ``gray (..., H, W)`` -> sigma ``(...)``."""
    H, W = gray.shape[-2:]
    x = gray.reshape(-1, 1, H, W)  # (N, 1, H, W)
    r = F.conv2d(x, _IMMERKAER.to(x)[None, None])  # (N, 1, H-2, W-2)
    sigma = math.sqrt(math.pi / 2) / (6 * (H - 2) * (W - 2)) * r.abs().sum((1, 2, 3))  # (N,)
    return sigma.view(gray.shape[:-2])


def gradient_energy(gray: Tensor, sigma: Tensor) -> Tensor:
    """Mean squared forward difference, less the ``4 sigma^2`` white noise of that level adds."""
    gx = gray[..., :, 1:] - gray[..., :, :-1]  # (..., H, W-1)
    gy = gray[..., 1:, :] - gray[..., :-1, :]  # (..., H-1, W)
    energy = gx.pow(2).mean((-1, -2)) + gy.pow(2).mean((-1, -2))  # (...)
    return (energy - 4 * sigma.pow(2)).clamp_min(1e-8)


@dataclass(frozen=True)
class ProxyWeights:
    """Scales of each penalty (in units of the statistic that make a penalty of 1 a clearly bad clip)."""

    blur: float = 1.0  # per unit of log gradient energy lost
    noise: float = 0.05  # sigma gained, grey levels in [0, 1]
    colour: float = 0.15  # mean + std moved, per channel
    flicker: float = 0.1  # second difference of mean colour
    jerk: float = 1.0  # coefficient of variation of the frame differences
    temporal_noise: float = 0.05  # frame-difference noise floor gained over the context's sigma


def visual_penalty(video: Tensor, w: ProxyWeights) -> Tensor:
    """Per generated frame ``(B, T-1)``: sharpness lost, noise gained, colour moved relative to ``x_0``."""
    gray = video.mean(2)  # (B, T, H, W)
    sigma = noise_sigma(gray)  # (B, T)
    energy = gradient_energy(gray, sigma)  # (B, T)
    blur = (energy[:, :1].log() - energy[:, 1:].log()).clamp_min(0)  # (B, T-1)
    noise = (sigma[:, 1:] - sigma[:, :1]).clamp_min(0)  # (B, T-1)
    mean, std = video.mean((-1, -2)), video.std((-1, -2))  # (B, T, 3)
    colour = ((mean[:, 1:] - mean[:, :1]).abs() + (std[:, 1:] - std[:, :1]).abs()).mean(-1)  # (B, T-1)
    return blur / w.blur + noise / w.noise + colour / w.colour


def motion_penalty(video: Tensor, w: ProxyWeights) -> Tensor:
    """Per clip ``(B,)``: flicker, jerkiness and noise of the frame-to-frame changes."""
    mean = video.mean((-1, -2))  # (B, T, 3)
    flicker = (mean[:, 2:] - 2 * mean[:, 1:-1] + mean[:, :-2]).abs().mean((1, 2))  # (B,)
    diff = (video[:, 1:] - video[:, :-1]).abs().mean((2, 3, 4))  # (B, T-1)
    jerk = diff.std(1) / diff.mean(1).clamp_min(1e-4)  # (B,)
    sigma0 = noise_sigma(video[:, 0].mean(1))  # (B,)
    step_sigma = noise_sigma((video[:, 1:] - video[:, :-1]).mean(2)) / math.sqrt(2)  # (B, T-1)
    temporal = (step_sigma.median(1).values - sigma0).clamp_min(0)  # (B,)
    return flicker / w.flicker + jerk / w.jerk + temporal / w.temporal_noise


class ProxyVideoQuality:
    """Weight-free proxy video evaluator (NOT VideoAlign): ``video (B, T, 3, H, W)`` -> ``VideoScores``.

    ``s_vis = mean_t exp(-visual_penalty_t)`` over the generated frames, ``s_mot = exp(-motion_penalty)``;
    both lie in (0, 1] and equal 1 for a static clean copy of ``x_0``. Needs ``T >= 3``.
    """

    def __init__(self, weights: ProxyWeights | None = None):
        self.weights = weights or ProxyWeights()

    def to(self, device: torch.device | str) -> ProxyVideoQuality:
        return self  # no parameters: it runs wherever the video is

    @torch.no_grad()
    def __call__(self, video: Tensor) -> VideoScores:
        check_video(video, "ProxyVideoQuality")
        if video.shape[1] < 3:
            raise ValueError(
                f"ProxyVideoQuality needs at least 3 frames to read motion, got T={video.shape[1]}"
            )
        video = video.float().clamp(0, 1)
        s_vis = torch.exp(-visual_penalty(video, self.weights)).mean(1)  # (B,)
        s_mot = torch.exp(-motion_penalty(video, self.weights))  # (B,)
        return VideoScores(s_vis=s_vis, s_mot=s_mot)
