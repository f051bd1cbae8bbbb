"""Video corruptions that generated rollouts suffer: blur, noise, colour shifts, flicker, JPEG.

Pure, batched functions on ``video (B, T, 3, H, W)`` in [0, 1] with one strength per clip ``(B,)``
(or a float for all). They train TinyGeometryNet to read imperfect video (its augmentations), measure
how the evaluators degrade, and check that ProxyVideoQuality ranks corrupted clips lower.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


def _per_clip(value: Tensor | float, video: Tensor) -> Tensor:
    v = torch.as_tensor(value, dtype=video.dtype, device=video.device)
    if v.ndim == 0:
        v = v.expand(video.shape[0])
    if v.shape != (video.shape[0],):
        raise ValueError(
            f"corruption strength must be a float or (B,) = ({video.shape[0]},), got {tuple(v.shape)}"
        )
    return v


def gaussian_blur(video: Tensor, sigma: Tensor | float, radius: int = 4) -> Tensor:
    """Separable Gaussian blur of standard deviation ``sigma`` pixels per clip (0 = unchanged)."""
    B, T, C, H, W = video.shape
    s = _per_clip(sigma, video).clamp_min(1e-3)  # (B,)
    x = torch.arange(-radius, radius + 1, device=video.device, dtype=video.dtype)  # (k,)
    k = torch.exp(-(x[None] ** 2) / (2 * s[:, None] ** 2))  # (B, k)
    k = k / k.sum(1, keepdim=True)  # (B, k)
    k = k.repeat_interleave(T * C, 0)[:, None, None]  # (BTC, 1, 1, k)
    y = video.reshape(1, B * T * C, H, W)  # (1, BTC, H, W)
    y = F.conv2d(F.pad(y, (radius, radius, 0, 0), mode="replicate"), k, groups=B * T * C)  # (1, BTC, H, W)
    y = F.conv2d(F.pad(y, (0, 0, radius, radius), mode="replicate"), k.transpose(-1, -2), groups=B * T * C)
    return y.view(B, T, C, H, W)


def gaussian_noise(video: Tensor, sigma: Tensor | float, generator: torch.Generator | None = None) -> Tensor:
    """Independent Gaussian pixel noise of standard deviation ``sigma`` per clip, clipped to [0, 1]."""
    s = _per_clip(sigma, video).view(-1, 1, 1, 1, 1)  # (B, 1, 1, 1, 1)
    noise = torch.randn(video.shape, generator=generator, device=video.device, dtype=video.dtype)
    return (video + s * noise).clamp(0, 1)


def colour_jitter(
    video: Tensor, brightness: Tensor, contrast: Tensor, saturation: Tensor, gamma: Tensor
) -> Tensor:
    """Per-clip brightness offset, contrast and saturation factors and gamma, each ``(B,)``."""
    col = lambda a: _per_clip(a, video).view(-1, 1, 1, 1, 1)  # (B, 1, 1, 1, 1)
    grey = video.mean(2, keepdim=True)  # (B, T, 1, H, W)
    x = grey + col(saturation) * (video - grey)  # (B, T, 3, H, W)
    mean = x.mean((1, 2, 3, 4), keepdim=True)  # (B, 1, 1, 1, 1)
    x = mean + col(contrast) * (x - mean) + col(brightness)  # (B, T, 3, H, W)
    return x.clamp(0, 1).pow(col(gamma))


def flicker(video: Tensor, amplitude: Tensor | float) -> Tensor:
    """Alternating per-frame brightness offsets ``+-amplitude`` on the generated frames (1..T-1)."""
    a = _per_clip(amplitude, video).view(-1, 1, 1, 1, 1)  # (B, 1, 1, 1, 1)
    T = video.shape[1]
    sign = torch.tensor([0.0] + [(-1.0) ** k for k in range(T - 1)], device=video.device, dtype=video.dtype)
    return (video + a * sign.view(1, T, 1, 1, 1)).clamp(0, 1)


def jpeg(video: Tensor, quality: Tensor | int) -> Tensor:
    """JPEG round trip of every frame through ``cv2.imencode`` at ``quality`` (1..100) per clip (on CPU)."""
    q = _per_clip(torch.as_tensor(quality, dtype=torch.float32), video.float()).round().int().tolist()
    frames = (video.detach().clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 1, 3, 4, 2).cpu().numpy()
    out = np.empty_like(frames)  # (B, T, H, W, 3) RGB
    for b in range(frames.shape[0]):
        for t in range(frames.shape[1]):
            ok, buf = cv2.imencode(".jpg", frames[b, t, ..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(q[b])])
            if not ok:
                raise RuntimeError(f"cv2.imencode failed on clip {b} frame {t} at quality {q[b]}")
            out[b, t] = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
    return torch.from_numpy(out).to(video.device, video.dtype).permute(0, 1, 4, 2, 3) / 255
