"""Ground-truth image metrics of the synthetic world: PSNR and SSIM of a rollout against the true render.

No real dataset can give these for counterfactual actions; the embedded world renders the exact video of
any trajectory, so a rollout can be scored against what the camera would really have seen. Both
functions are pure and batched over any leading dimensions of ``(..., 3, H, W)`` frames in [0, 1].
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# Identical images have an infinite PSNR; the cap keeps tables and JSON finite (100 dB = MSE 1e-10).
PSNR_MAX_DB = 100.0


def _check_pair(pred: torch.Tensor, target: torch.Tensor, who: str) -> None:
    if pred.shape != target.shape:
        raise ValueError(
            f"{who}: pred {tuple(pred.shape)} and target {tuple(target.shape)} must have one shape"
        )
    if pred.ndim < 3 or pred.shape[-3] != 3:
        raise ValueError(f"{who} expects frames (..., 3, H, W), got {tuple(pred.shape)}")
    if not (pred.is_floating_point() and target.is_floating_point()):
        raise ValueError(f"{who} expects floating frames in [0, 1]; divide uint8 by 255 first")


def psnr(pred: torch.Tensor, target: torch.Tensor, *, data_range: float = 1.0) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB of each frame, ``(..., 3, H, W) -> (...)``, capped at 100 dB."""
    _check_pair(pred, target, "psnr")
    mse = (pred.double() - target.double()).pow(2).mean(dim=(-3, -2, -1))  # (...)
    floor = data_range**2 * 10.0 ** (-PSNR_MAX_DB / 10.0)
    return (10.0 * torch.log10(data_range**2 / mse.clamp_min(floor))).to(pred.dtype)  # (...)


def gaussian_window(kernel_size: int, sigma: float, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Normalised 1-D Gaussian ``(kernel_size,)`` centred on the middle tap."""
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be a positive odd integer, got {kernel_size}")
    if sigma <= 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    x = torch.arange(kernel_size, dtype=dtype) - (kernel_size - 1) / 2  # (k,)
    g = torch.exp(-(x**2) / (2 * sigma**2))  # (k,)
    return g / g.sum()


def _blur(x: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Separable 'valid' Gaussian filter of ``(N, C, H, W)`` maps -> ``(N, C, H-k+1, W-k+1)``."""
    C, k = x.shape[1], g.numel()
    gh = g.view(1, 1, 1, k).expand(C, 1, 1, k)  # (C, 1, 1, k)
    gv = g.view(1, 1, k, 1).expand(C, 1, k, 1)  # (C, 1, k, 1)
    return F.conv2d(F.conv2d(x, gh, groups=C), gv, groups=C)


def ssim(
    pred: torch.Tensor,
    target: torch.Tensor,
    *,
    data_range: float = 1.0,
    kernel_size: int = 11,
    sigma: float = 1.5,
    k1: float = 0.01,
    k2: float = 0.03,
) -> torch.Tensor:
    """Structural similarity (Wang et al. 2004) of each frame, ``(..., 3, H, W) -> (...)``.

    Local statistics come from an ``kernel_size`` Gaussian window of std ``sigma`` (11 and 1.5, the
    paper's choice), population (co)variances, and the SSIM map is averaged over the window positions
    that fit inside the image (no padding) and over the colour channels.
    """
    _check_pair(pred, target, "ssim")
    H, W = pred.shape[-2:]
    if min(H, W) < kernel_size:
        raise ValueError(f"ssim needs frames of at least {kernel_size} x {kernel_size} pixels, got {H} x {W}")
    lead = pred.shape[:-3]
    x = pred.double().reshape(-1, 3, H, W)  # (N, 3, H, W)
    y = target.double().reshape(-1, 3, H, W)  # (N, 3, H, W)
    g = gaussian_window(kernel_size, sigma).to(x.device)  # (k,)
    mu_x, mu_y = _blur(x, g), _blur(y, g)  # (N, 3, H', W')
    var_x = _blur(x * x, g) - mu_x**2  # (N, 3, H', W')
    var_y = _blur(y * y, g) - mu_y**2  # (N, 3, H', W')
    cov_xy = _blur(x * y, g) - mu_x * mu_y  # (N, 3, H', W')
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    ssim_map = ((2 * mu_x * mu_y + c1) * (2 * cov_xy + c2)) / (
        (mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2)
    )  # (N, 3, H', W')
    return ssim_map.mean(dim=(-3, -2, -1)).reshape(lead).to(pred.dtype)  # (...)


def video_psnr_ssim(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean PSNR and SSIM over the generated frames 1..T-1 of ``(B, T, 3, H, W)`` videos -> ``(B,), (B,)``.

    Frame 0 is the conditioning frame every method is given, so it is left out of the score.
    """
    if pred.ndim != 5 or pred.shape[1] < 2:
        raise ValueError(
            f"video_psnr_ssim expects (B, T, 3, H, W) videos with T >= 2, got {tuple(pred.shape)}"
        )
    return psnr(pred[:, 1:], target[:, 1:]).mean(1), ssim(pred[:, 1:], target[:, 1:]).mean(1)


__all__ = ["PSNR_MAX_DB", "gaussian_window", "psnr", "ssim", "video_psnr_ssim"]
