"""Depth temporal reprojection inliers (DTRI, paper 3.2 (3), docs/conventions.md): the one home of its scores.

``dtri`` scores ``N`` frame pairs, ``dtri_pair_ratios`` the consecutive pairs of each video and
``sequence_dtri`` their mean per video (``r_dtr``, which the DTRI reward is). A ratio over no valid
pixel is NaN (no evidence), and a mean over pairs keeps it. The options are checked by
``rlwg.ops.reference.check_dtri_options`` where they enter: ``dtri_counts``, and the ``DTRI`` metric and
the DTRI reward when built.

A pair's pose and intrinsics must describe a camera: finite ``R``, ``t``, ``K`` with focal lengths
``fx, fy > 0``. ``dtri`` and the ``DTRI`` metric refuse a pair that does not (a pooled count would
otherwise quietly become the other pairs' alone); ``dtri_pair_ratios`` and ``sequence_dtri``, which score
an evaluator's reading of rollouts, give such a pair NaN (no evidence: the rollout is invalid).
"""

from __future__ import annotations

import torch
from torch import Tensor

from rlwg.metrics.functional._checks import check_float
from rlwg.ops import dtri_counts
from rlwg.ops.reference import DTRI_DEFAULTS


def dtri_ratio(inliers: Tensor, valid: Tensor) -> Tensor:
    """``DTRI_t = inliers / valid`` of counted pairs, float64, NaN where no pixel is valid (no evidence)."""
    ratio = inliers.to(torch.float64) / valid.clamp_min(1).to(torch.float64)  # (N,)
    return torch.where(valid > 0, ratio, torch.full_like(ratio, float("nan")))  # (N,)


def _pair_intrinsics(K: Tensor, n: int, name: str) -> Tensor:
    if not isinstance(K, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor (3, 3) or (N, 3, 3), got {type(K).__name__}")
    if K.shape == (3, 3):
        return K.expand(n, 3, 3)
    if K.shape != (n, 3, 3):
        raise ValueError(f"{name} must have shape (3, 3) or (N, 3, 3) = ({n}, 3, 3), got {tuple(K.shape)}")
    return K


def _usable_pairs(R: Tensor, t: Tensor, K_src: Tensor, K_tgt: Tensor) -> dict[str, Tensor]:
    """Per check, ``(N,)`` True where a pair passes it: finite ``R``, ``t``, ``K``s, focal lengths > 0."""
    checks = {f"{name} holds NaN or inf": torch.isfinite(x).flatten(1).all(dim=1) for name, x in
              (("R", R), ("t", t), ("K_src", K_src), ("K_tgt", K_tgt))}  # fmt: skip
    for name, K in (("K_src", K_src), ("K_tgt", K_tgt)):
        checks[f"{name}'s focal lengths fx, fy must be > 0 pixels"] = (K[:, 0, 0] > 0) & (K[:, 1, 1] > 0)
    return checks


def _dtri_update(
    *pairs: Tensor, gamma: float, min_depth: float, sampling: str, who: str = "dtri", strict: bool = True
) -> tuple[Tensor, Tensor, Tensor]:
    """Inlier and valid pixel counts ``(N,)`` int64 of ``N`` pairs carried by ``X_tgt = R X_src + t``, and
    ``usable (N,)``: the pair's pose and intrinsics describe a camera. ``pairs`` are :func:`dtri`'s six
    tensors ``depth_src, depth_tgt, R, t, K_src, K_tgt`` in that order. ``strict`` raises, naming ``who``
    and the first such pair, unless every pair is usable."""
    depth_src, depth_tgt, R, t, K_src, K_tgt = pairs
    if not isinstance(depth_src, Tensor) or depth_src.ndim != 3:
        got = tuple(depth_src.shape) if isinstance(depth_src, Tensor) else type(depth_src).__name__
        raise ValueError(f"depth_src must be a (N, H, W) tensor of z-depths, got {got}")
    n = depth_src.shape[0]
    K_src = _pair_intrinsics(K_src, n, "K_src")  # (N, 3, 3)
    K_tgt = _pair_intrinsics(K_tgt, n, "K_tgt")  # (N, 3, 3)
    inliers, valid = dtri_counts(
        depth_src, depth_tgt, R, t, K_src, K_tgt, gamma=gamma, min_depth=min_depth, sampling=sampling
    )  # (N,), (N,)
    checks = _usable_pairs(R, t, K_src, K_tgt)
    usable = torch.stack(list(checks.values())).all(dim=0)  # (N,)
    if strict and not bool(usable.all()):
        for problem, ok in checks.items():
            if not bool(ok.all()):
                k = int((~ok).nonzero()[0, 0])
                raise ValueError(
                    f"{who}: pair {k}: {problem}; a pair without a camera pose and intrinsics has no DTRI "
                    "(leave out the pairs the evaluator could not read)"
                )
    return inliers, valid, usable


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
    gamma: float = DTRI_DEFAULTS["gamma"],
    min_depth: float = DTRI_DEFAULTS["min_depth"],
    sampling: str = DTRI_DEFAULTS["sampling"],
    per_pair: bool = False,
) -> Tensor:
    """DTRI of ``N`` pairs: depths ``(N, H, W)``, ``R (N, 3, 3)``, ``t (N, 3)``, intrinsics ``(3, 3)``
    or ``(N, 3, 3)``.

    ``per_pair=False`` pools the pixels of all pairs (``sum inliers / sum valid``); ``per_pair=True``
    averages the per-pair ratios, as the paper's ``r_dtr = mean_t DTRI_t`` does. Returns a 0-dim float32,
    NaN where there is no evidence (no valid pixel at all; with ``per_pair``, in some pair).
    """
    options = dict(gamma=gamma, min_depth=min_depth, sampling=sampling)
    inliers, valid, _ = _dtri_update(depth_src, depth_tgt, R, t, K_src, K_tgt, **options)  # (N,), (N,)
    if per_pair:
        return dtri_ratio(inliers, valid).mean().float()
    return _dtri_compute(inliers, valid)


def dtri_pair_ratios(depth: Tensor, R_rel: Tensor, t_rel: Tensor, K: Tensor, **options) -> Tensor:
    """``DTRI_t = inliers / valid`` of each consecutive pair ``(t, t+1)``: ``(B, T-1)``, NaN if none is valid
    or the pair's pose or intrinsics describe no camera (NaN, inf, a focal length <= 0).

    ``depth (B, T, H, W)`` z-depth; ``R_rel (B, T-1, 3, 3)``, ``t_rel (B, T-1, 3)`` carry camera-t points
    into camera t+1 (``X_{t+1} = R_rel X_t + t_rel``); ``K`` is ``(B, T, 3, 3)`` per frame or ``(B, 3, 3)``
    / ``(3, 3)`` shared by all frames. ``options``: keywords of :data:`DTRI_DEFAULTS` (``gamma``,
    ``min_depth``, ``sampling``), each defaulting to its value there.
    """
    unknown = sorted(set(options) - set(DTRI_DEFAULTS))
    if unknown:
        raise ValueError(f"dtri_pair_ratios takes the options {sorted(DTRI_DEFAULTS)}, got {unknown}")
    check_float(depth, "depth", "(B, T, H, W)")
    if depth.ndim != 4 or depth.shape[1] < 2:
        raise ValueError(f"depth must have shape (B, T, H, W) with T >= 2, got {tuple(depth.shape)}")
    B, T, H, W = depth.shape
    P = T - 1
    if tuple(R_rel.shape) != (B, P, 3, 3) or tuple(t_rel.shape) != (B, P, 3):
        raise ValueError(
            f"for depth {tuple(depth.shape)} the pair poses must be R_rel ({B}, {P}, 3, 3) and "
            f"t_rel ({B}, {P}, 3), "
            f"got {tuple(R_rel.shape)} and {tuple(t_rel.shape)}"
        )
    if K.shape == (3, 3):
        K = K.expand(B, T, 3, 3)
    elif K.shape == (B, 3, 3):
        K = K[:, None].expand(B, T, 3, 3)
    elif K.shape != (B, T, 3, 3):
        raise ValueError(f"K must have shape (3, 3), ({B}, 3, 3) or ({B}, {T}, 3, 3), got {tuple(K.shape)}")
    dtype = depth.dtype
    inliers, valid, usable = _dtri_update(
        depth[:, :-1].reshape(B * P, H, W),  # (B*P, H, W)
        depth[:, 1:].reshape(B * P, H, W),  # (B*P, H, W)
        R_rel.to(dtype).reshape(B * P, 3, 3),
        t_rel.to(dtype).reshape(B * P, 3),
        K[:, :-1].to(dtype).reshape(B * P, 3, 3),
        K[:, 1:].to(dtype).reshape(B * P, 3, 3),
        **{**DTRI_DEFAULTS, **options},
        who="dtri_pair_ratios",
        strict=False,
    )  # (B*P,), (B*P,), (B*P,)
    ratio = torch.where(usable, dtri_ratio(inliers, valid), float("nan"))  # (B*P,)
    return ratio.to(dtype).reshape(B, P)  # (B, P)  DTRI_t


def sequence_dtri(depth: Tensor, R_rel: Tensor, t_rel: Tensor, K: Tensor, **options) -> Tensor:
    """``r_dtr = mean_t DTRI_t`` over the consecutive pairs of ``depth (B, T, H, W)`` -> ``(B,)``.

    Arguments and keyword ``options`` as :func:`dtri_pair_ratios`; NaN for a sequence with a pair of no
    valid pixel.
    """
    return dtri_pair_ratios(depth, R_rel, t_rel, K, **options).mean(dim=1)  # (B,)  r_dtr
