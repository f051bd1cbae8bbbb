"""Ground-truth image metrics of the synthetic world: PSNR and SSIM of a rollout against the true render.

No real dataset can give these for counterfactual actions; the embedded world renders the exact video of
any trajectory, so a rollout can be scored against what the camera would really have seen. Both
functions are torchmetrics' (``torchmetrics.functional.image``), per frame and batched over any
leading dimensions of ``(..., 3, H, W)`` frames in [0, 1].
"""

from __future__ import annotations

import torch
from torchmetrics.functional.image import peak_signal_noise_ratio, structural_similarity_index_measure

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
    """Peak signal-to-noise ratio in dB of each frame, ``(..., 3, H, W) -> (...)``, capped at 100 dB.

    torchmetrics' ``peak_signal_noise_ratio`` per frame, computed in float64.
    """
    _check_pair(pred, target, "psnr")
    lead, (H, W) = pred.shape[:-3], pred.shape[-2:]
    x = pred.double().reshape(-1, 3, H, W)  # (N, 3, H, W)
    y = target.double().reshape(-1, 3, H, W)  # (N, 3, H, W)
    db = peak_signal_noise_ratio(x, y, data_range=data_range, reduction="none", dim=(1, 2, 3))  # (N,)
    return db.clamp(max=PSNR_MAX_DB).reshape(lead).to(pred.dtype)  # (...)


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

    torchmetrics' ``structural_similarity_index_measure``: local statistics from a ``kernel_size``
    Gaussian window of std ``sigma`` (11 and 1.5, the paper's choice). Its map is averaged here over
    the window positions that fit inside the image, as in Wang et al.'s reference code (torchmetrics'
    own mean also counts the reflect-padded border, about 0.04 lower on 64 x 64 frames), and over the
    colour channels. Computed in float64 for float64 frames, else in float32 (float64 convolutions
    are 17 times slower on the CPU; float32 agrees to 1e-5).
    """
    _check_pair(pred, target, "ssim")
    H, W = pred.shape[-2:]
    if kernel_size < 1 or kernel_size % 2 == 0:
        raise ValueError(f"kernel_size must be a positive odd integer, got {kernel_size}")
    if min(H, W) < kernel_size:
        raise ValueError(f"ssim needs frames of at least {kernel_size} x {kernel_size} pixels, got {H} x {W}")
    # torchmetrics sizes its Gaussian window from sigma; the window asked for must be that one
    if int(3.5 * sigma + 0.5) * 2 + 1 != kernel_size:
        raise ValueError(
            f"kernel_size {kernel_size} with sigma {sigma}: torchmetrics' Gaussian window for that sigma has "
            f"{int(3.5 * sigma + 0.5) * 2 + 1} taps; pass that kernel_size"
        )
    lead, dtype = pred.shape[:-3], torch.float64 if pred.dtype == torch.float64 else torch.float32
    x = pred.to(dtype).reshape(-1, 3, H, W)  # (N, 3, H, W)
    y = target.to(dtype).reshape(-1, 3, H, W)  # (N, 3, H, W)
    _, ssim_map = structural_similarity_index_measure(
        x, y, sigma=sigma, data_range=data_range, k1=k1, k2=k2, reduction="none", return_full_image=True
    )  # (N, 3, H, W), reflect padding in the border of width kernel_size // 2
    p = kernel_size // 2
    inside = ssim_map[..., p : H - p, p : W - p]  # (N, 3, H-k+1, W-k+1)
    return inside.mean(dim=(-3, -2, -1)).reshape(lead).to(pred.dtype)  # (...)


def video_psnr_ssim(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean PSNR and SSIM over the generated frames 1..T-1 of ``(B, T, 3, H, W)`` videos -> ``(B,), (B,)``.

    Frame 0 is the conditioning frame every method is given, so it is left out of the score.
    """
    if pred.ndim != 5 or pred.shape[1] < 2:
        raise ValueError(
            f"video_psnr_ssim expects (B, T, 3, H, W) videos with T >= 2, got {tuple(pred.shape)}"
        )
    return psnr(pred[:, 1:], target[:, 1:]).mean(1), ssim(pred[:, 1:], target[:, 1:]).mean(1)


__all__ = ["PSNR_MAX_DB", "psnr", "ssim", "video_psnr_ssim"]
