"""Independent NumPy references and random inputs shared by the metric, reward and ops tests."""

import math

import numpy as np
import torch


def numpy_dtri_counts(d_src, d_tgt, R, t, K_src, K_tgt, gamma=0.03, min_depth=1e-3):
    """Inlier and valid counts of one pair, a plain per-pixel loop over docs/conventions.md's rules."""
    H, W = d_src.shape
    inl = val = 0
    for i in range(H):
        for j in range(W):
            d = d_src[i, j]
            if not (np.isfinite(d) and d > 0):
                continue
            X = np.array([(j - K_src[0, 2]) / K_src[0, 0] * d, (i - K_src[1, 2]) / K_src[1, 1] * d, d])
            Xt = R @ X + t
            z = Xt[2]
            if not z > min_depth:
                continue
            uu = math.floor(K_tgt[0, 0] * Xt[0] / z + K_tgt[0, 2] + 0.5)
            vv = math.floor(K_tgt[1, 1] * Xt[1] / z + K_tgt[1, 2] + 0.5)
            if not (0 <= uu < W and 0 <= vv < H):
                continue
            s = d_tgt[vv, uu]
            if not (np.isfinite(s) and s > 0):
                continue
            val += 1
            inl += abs(s - z) / z < gamma
    return inl, val


def numpy_dtri_ratio(d_src, d_tgt, R, t, K_src, K_tgt, gamma=0.03, min_depth=1e-3):
    """``DTRI_t`` of one pair from the per-pixel loop, 0 when nothing is valid."""
    inl, val = numpy_dtri_counts(d_src, d_tgt, R, t, K_src, K_tgt, gamma, min_depth)
    return inl / val if val else 0.0


def intrinsics(H, W, hfov_deg=70.0, dtype=torch.float64):
    f = (W / 2) / math.tan(math.radians(hfov_deg) / 2)
    return torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=dtype)


def small_rotations(n, scale, generator, dtype=torch.float64):
    """Rotations about random axes by angles up to ``scale`` rad (Rodrigues, written here)."""
    axis = torch.randn(n, 3, generator=generator, dtype=dtype)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = (torch.rand(n, generator=generator, dtype=dtype) * scale)[:, None, None]
    k = torch.zeros(n, 3, 3, dtype=dtype)
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k = k - k.transpose(1, 2)
    return torch.eye(3, dtype=dtype) + torch.sin(angle) * k + (1 - torch.cos(angle)) * (k @ k)


def random_pairs(n, H=7, W=9, seed=0, dtype=torch.float64):
    """``n`` pairs of noisy planes with small camera motions: a mix of inliers and outliers."""
    g = torch.Generator().manual_seed(seed)
    d_src = 2.0 + torch.rand(n, H, W, generator=g, dtype=dtype)
    d_tgt = d_src + 0.08 * torch.randn(n, H, W, generator=g, dtype=dtype)
    d_src[torch.rand(n, H, W, generator=g) < 0.05] = float("nan")
    R = small_rotations(n, 0.03, g, dtype)
    t = 0.03 * torch.randn(n, 3, generator=g, dtype=dtype)
    K = intrinsics(H, W, dtype=dtype).expand(n, 3, 3).clone()
    K[:, 0, 0] *= 1 + 0.05 * torch.rand(n, generator=g, dtype=dtype)
    return d_src, d_tgt, R, t, K
