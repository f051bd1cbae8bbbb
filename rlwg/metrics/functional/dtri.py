"""Depth temporal reprojection inlier ratio (DTRI) of frame pairs (paper 3.2 (3), CONVENTIONS.md)."""

from __future__ import annotations

from torch import Tensor

from rlwg.ops import dtri_counts
from rlwg.rewards.functional import dtri_ratio


def _pair_intrinsics(K: Tensor, n: int, name: str) -> Tensor:
    if not isinstance(K, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor (3, 3) or (N, 3, 3), got {type(K).__name__}")
    if K.shape == (3, 3):
        return K.expand(n, 3, 3)
    if K.shape != (n, 3, 3):
        raise ValueError(f"{name} must have shape (3, 3) or (N, 3, 3) = ({n}, 3, 3), got {tuple(K.shape)}")
    return K


def _dtri_update(
    depth_src: Tensor,
    depth_tgt: Tensor,
    R: Tensor,
    t: Tensor,
    K_src: Tensor,
    K_tgt: Tensor,
    gamma: float,
    min_depth: float,
    sampling: str,
) -> tuple[Tensor, Tensor]:
    """Inlier and valid pixel counts ``(N,)`` int64 of ``N`` pairs carried by ``X_tgt = R X_src + t``."""
    if not isinstance(depth_src, Tensor) or depth_src.ndim != 3:
        got = tuple(depth_src.shape) if isinstance(depth_src, Tensor) else type(depth_src).__name__
        raise ValueError(f"depth_src must be a (N, H, W) tensor of z-depths, got {got}")
    if not gamma > 0:
        raise ValueError(f"gamma must be > 0 (a relative depth tolerance such as 0.03), got {gamma}")
    if not min_depth >= 0:
        raise ValueError(f"min_depth must be >= 0 metres, got {min_depth}")
    n = depth_src.shape[0]
    K_src = _pair_intrinsics(K_src, n, "K_src")  # (N, 3, 3)
    K_tgt = _pair_intrinsics(K_tgt, n, "K_tgt")  # (N, 3, 3)
    return dtri_counts(
        depth_src, depth_tgt, R, t, K_src, K_tgt, gamma=gamma, min_depth=min_depth, sampling=sampling
    )  # (N,), (N,)


def _dtri_compute(inliers: Tensor, valid: Tensor) -> Tensor:
    """Pooled ratio ``sum inliers / sum valid`` (NaN when nothing is valid: no evidence), float32."""
    return dtri_ratio(inliers.sum(), valid.sum()).float()


def dtri(
    depth_src: Tensor,
    depth_tgt: Tensor,
    R: Tensor,
    t: Tensor,
    K_src: Tensor,
    K_tgt: Tensor,
    *,
    gamma: float = 0.03,
    min_depth: float = 1e-3,
    sampling: str = "nearest",
    per_pair: bool = False,
) -> Tensor:
    """DTRI of ``N`` pairs: depths ``(N, H, W)``, ``R (N, 3, 3)``, ``t (N, 3)``, intrinsics ``(3, 3)``
    or ``(N, 3, 3)``.

    ``per_pair=False`` pools the pixels of all pairs (``sum inliers / sum valid``); ``per_pair=True``
    averages the per-pair ratios, as the paper's ``r_dtr = mean_t DTRI_t`` does. Returns a 0-dim float32,
    NaN where there is no evidence (no valid pixel at all; with ``per_pair``, in some pair).
    """
    inliers, valid = _dtri_update(depth_src, depth_tgt, R, t, K_src, K_tgt, gamma, min_depth, sampling)
    if per_pair:
        return dtri_ratio(inliers, valid).mean().float()
    return _dtri_compute(inliers, valid)
