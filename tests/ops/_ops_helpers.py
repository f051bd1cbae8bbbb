"""Helpers shared by the rlwg.ops tests."""

import math

import pytest
import torch

import rlwg.ops as ops

HAS_EXT = ops.ops.EXTENSION.source is not None
needs_ext = pytest.mark.skipif(not HAS_EXT, reason=f"rlwg extension not loaded: {ops.ops.EXTENSION.detail}")
needs_cuda_ext = pytest.mark.skipif(
    not (torch.cuda.is_available() and "compiled" in ops.backend_info()["dtri_counts"]["cuda"]),
    reason="needs a GPU and the extension's CUDA kernels",
)


def random_rotations(n: int, generator=None, dtype=torch.float64, scale: float = 3.0) -> torch.Tensor:
    """(n, 3, 3) rotations from random axis-angle vectors, via Rodrigues in float64."""
    w = (torch.rand(n, 3, generator=generator, dtype=torch.float64) * 2 - 1) * scale
    return rodrigues(w).to(dtype)


def rodrigues(w: torch.Tensor) -> torch.Tensor:
    """Axis-angle (n, 3) -> (n, 3, 3), float64, exact formula R = I + sin(a) K + (1 - cos(a)) K^2."""
    w = w.double()
    a = torch.linalg.vector_norm(w, dim=-1, keepdim=True)  # (n, 1)
    k = torch.where(a > 0, w / a.clamp_min(1e-300), torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    K = torch.zeros(w.shape[0], 3, 3, dtype=torch.float64)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    a = a[:, :, None]
    return torch.eye(3, dtype=torch.float64) + torch.sin(a) * K + (1 - torch.cos(a)) * (K @ K)


def intrinsics(N, H, W, f=None):
    f = f or 0.9 * W
    K = torch.tensor(
        [[f, 0.0, (W - 1) / 2], [0.0, f * 1.05, (H - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float64
    )
    return K.expand(N, 3, 3).clone()


def random_case(N, H, W, gen, invalid_frac=0.1):
    ds = torch.rand(N, H, W, generator=gen, dtype=torch.float64) * 4 + 1
    dt = ds + torch.randn(N, H, W, generator=gen, dtype=torch.float64) * 0.05  # near-consistent target
    for d in (ds, dt):
        m = torch.rand(N, H, W, generator=gen) < invalid_frac
        d[m] = torch.tensor([0.0, -1.0, math.nan, math.inf])[
            torch.randint(0, 4, (int(m.sum()),), generator=gen)
        ].double()
    R = rodrigues(torch.randn(N, 3, generator=gen, dtype=torch.float64) * 0.05)
    t = torch.randn(N, 3, generator=gen, dtype=torch.float64) * 0.1
    K = intrinsics(N, H, W)
    return ds, dt, R, t, K, K.clone()
