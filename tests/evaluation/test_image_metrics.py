"""PSNR and SSIM against float64 NumPy references and exact answers."""

import math

import numpy as np
import pytest
import torch

from rlwg.evaluation.image_metrics import PSNR_MAX_DB, gaussian_window, psnr, ssim, video_psnr_ssim


def _np_ssim(x: np.ndarray, y: np.ndarray, k: int = 11, sigma: float = 1.5) -> float:
    """Naive SSIM of two (3, H, W) float64 images: a 2-D Gaussian-weighted window at every valid position."""
    c1, c2 = 0.01**2, 0.03**2
    r = np.arange(k) - (k - 1) / 2
    g = np.exp(-(r**2) / (2 * sigma**2))
    w = np.outer(g, g)
    w /= w.sum()
    H, W = x.shape[1:]
    vals = []
    for c in range(3):
        for i in range(H - k + 1):
            for j in range(W - k + 1):
                a, b = x[c, i : i + k, j : j + k], y[c, i : i + k, j : j + k]
                ma, mb = (w * a).sum(), (w * b).sum()
                va, vb = (w * (a - ma) ** 2).sum(), (w * (b - mb) ** 2).sum()
                cov = (w * (a - ma) * (b - mb)).sum()
                vals.append(((2 * ma * mb + c1) * (2 * cov + c2)) / ((ma**2 + mb**2 + c1) * (va + vb + c2)))
    return float(np.mean(vals))


def test_ssim_matches_naive_float64_reference():
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(2, 3, 16, 19, generator=gen)
    y = (x + 0.2 * torch.randn(2, 3, 16, 19, generator=gen)).clamp(0, 1)
    got = ssim(x.double(), y.double())
    for b in range(2):
        want = _np_ssim(x[b].double().numpy(), y[b].double().numpy())
        assert got[b].item() == pytest.approx(want, abs=1e-10)
    # float32 inputs are computed in float64 inside and agree to float32 precision
    assert ssim(x, y).dtype == torch.float32
    torch.testing.assert_close(ssim(x, y).double(), got, atol=1e-6, rtol=0)


def test_ssim_exact_answers():
    x = torch.rand(4, 3, 24, 24)
    torch.testing.assert_close(ssim(x, x), torch.ones(4))
    # two constant images: no variance, so SSIM reduces to the luminance term (2ab + C1) / (a^2 + b^2 + C1)
    a, b = 0.3, 0.7
    c1 = 0.01**2
    got = ssim(
        torch.full((1, 3, 12, 12), a, dtype=torch.float64), torch.full((1, 3, 12, 12), b, dtype=torch.float64)
    )
    assert got.item() == pytest.approx((2 * a * b + c1) / (a * a + b * b + c1), abs=1e-12)
    # symmetric in its arguments, and an inverted image is far from the original
    y = torch.rand(4, 3, 24, 24)
    torch.testing.assert_close(ssim(x, y), ssim(y, x))
    assert (ssim(x, 1 - x) < 0.1).all()


def test_psnr_reference_and_cap():
    x = torch.rand(2, 5, 3, 8, 8, dtype=torch.float64)
    y = (x + 0.05 * torch.randn_like(x)).clamp(0, 1)
    want = 10 * np.log10(1.0 / ((x - y).numpy() ** 2).mean(axis=(-3, -2, -1)))
    np.testing.assert_allclose(psnr(x, y).numpy(), want, rtol=1e-12)
    # a uniform error of 0.1 is exactly 20 dB; identical images hit the documented cap
    assert psnr(torch.zeros(1, 3, 4, 4), torch.full((1, 3, 4, 4), 0.1)).item() == pytest.approx(
        20.0, abs=1e-4
    )
    assert psnr(x, x).max().item() == pytest.approx(PSNR_MAX_DB)


def test_video_scores_skip_the_context_frame():
    truth = torch.rand(2, 4, 3, 16, 16)
    pred = truth.clone()
    pred[:, 0] = 0  # a wrong context frame does not count: every method is given frame 0
    p, s = video_psnr_ssim(pred, truth)
    torch.testing.assert_close(s, torch.ones(2))
    assert torch.allclose(p, torch.full((2,), PSNR_MAX_DB))
    pred[:, 2] = (pred[:, 2] + 0.1).clamp(0, 1)
    p, s = video_psnr_ssim(pred, truth)
    frame_psnr = psnr(pred[:, 2], truth[:, 2])
    torch.testing.assert_close(p, (2 * PSNR_MAX_DB + frame_psnr) / 3)


def test_gaussian_window_and_errors():
    g = gaussian_window(11, 1.5)
    assert g.sum().item() == pytest.approx(1.0) and torch.equal(g, g.flip(0))
    assert g[5] / g[6] == pytest.approx(math.exp(1 / (2 * 1.5**2)))
    with pytest.raises(ValueError, match="odd"):
        gaussian_window(10, 1.5)
    with pytest.raises(ValueError, match="one shape"):
        ssim(torch.rand(1, 3, 16, 16), torch.rand(1, 3, 16, 15))
    with pytest.raises(ValueError, match="at least 11"):
        ssim(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8))
    with pytest.raises(ValueError, match="uint8"):
        psnr(torch.zeros(1, 3, 4, 4, dtype=torch.uint8), torch.zeros(1, 3, 4, 4, dtype=torch.uint8))
