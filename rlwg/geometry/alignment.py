"""Aligning an estimated trajectory to a commanded one: least-squares scale and Umeyama similarity."""

import torch
from torch import Tensor


def _check_points(a: Tensor, b: Tensor, name_a: str, name_b: str) -> None:
    if a.shape != b.shape or a.shape[-1] != 3 or a.dim() < 2:
        raise ValueError(
            f"{name_a} and {name_b} must share a shape (..., N, 3): {tuple(a.shape)} and {tuple(b.shape)}"
        )


def align_scale_lstsq(t_est: Tensor, t_cmd: Tensor, eps: float = 1e-12) -> Tensor:
    """The scale ``s (...)`` minimising ``sum_n ||s t_est[n] - t_cmd[n]||^2`` over ``(..., N, 3)`` positions.

    Closed form ``s = <t_est, t_cmd> / <t_est, t_est>``; an estimate with no motion (``<t_est, t_est>
    <= eps``) carries no scale information and gets ``s = 0``, which leaves it unchanged.
    """
    _check_points(t_est, t_cmd, "t_est", "t_cmd")
    num = (t_est * t_cmd).sum(dim=(-1, -2))  # (...)
    den = (t_est * t_est).sum(dim=(-1, -2))  # (...)
    return torch.where(den > eps, num / den.clamp_min(eps), torch.zeros_like(num))


def umeyama(src: Tensor, dst: Tensor, with_scale: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """Similarity ``(s (...), R (..., 3, 3), t (..., 3))`` minimising ``sum_n ||dst_n - (s R src_n + t)||^2``.

    Umeyama (1991): SVD of the cross-covariance, with the reflection fix ``diag(1, 1, det(U V^T))``.
    ``src`` and ``dst`` are ``(..., N, 3)`` with ``N >= 3`` non-collinear points for a unique ``R``.
    ``with_scale=False`` fixes ``s = 1`` (a rigid fit).
    """
    _check_points(src, dst, "src", "dst")
    if src.shape[-2] < 3:
        raise ValueError(f"umeyama needs at least 3 point pairs, got N = {src.shape[-2]}")
    mu_src = src.mean(dim=-2, keepdim=True)  # (..., 1, 3)
    mu_dst = dst.mean(dim=-2, keepdim=True)  # (..., 1, 3)
    xs, xd = src - mu_src, dst - mu_dst  # (..., N, 3)
    sigma = xd.transpose(-1, -2) @ xs / src.shape[-2]  # (..., 3, 3)
    U, D, Vh = torch.linalg.svd(sigma)  # (..., 3, 3), (..., 3), (..., 3, 3)
    sign = torch.sign(torch.linalg.det(U @ Vh))  # (...)
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    S = torch.ones_like(D)  # (..., 3)
    S[..., 2] = sign
    R = U @ (S.unsqueeze(-1) * Vh)  # (..., 3, 3)
    if with_scale:
        var_src = (xs * xs).sum(dim=(-1, -2)) / src.shape[-2]  # (...)
        s = (D * S).sum(dim=-1) / var_src.clamp_min(1e-12)  # (...)
    else:
        s = torch.ones_like(D[..., 0])  # (...)
    t = mu_dst.squeeze(-2) - s.unsqueeze(-1) * (R @ mu_src.squeeze(-2).unsqueeze(-1)).squeeze(-1)  # (..., 3)
    return s, R, t
