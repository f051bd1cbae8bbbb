"""PSNR and SSIM against float64 NumPy references and exact answers."""

import numpy as np
import pytest
import torch

from rlwg.evaluation.image_metrics import PSNR_MAX_DB, psnr, ssim, video_psnr_ssim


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
    # torchmetrics converts to dB with a float32 log(10): 1e-6 dB off the float64 answer
    np.testing.assert_allclose(psnr(x, y).numpy(), want, rtol=1e-7)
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


def test_errors_name_what_is_wrong():
    with pytest.raises(ValueError, match="odd"):
        ssim(torch.rand(1, 3, 16, 16), torch.rand(1, 3, 16, 16), kernel_size=10)
    with pytest.raises(ValueError, match="taps"):
        ssim(torch.rand(1, 3, 16, 16), torch.rand(1, 3, 16, 16), kernel_size=7)
    with pytest.raises(ValueError, match="one shape"):
        ssim(torch.rand(1, 3, 16, 16), torch.rand(1, 3, 16, 15))
    with pytest.raises(ValueError, match="at least 11"):
        ssim(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8))
    with pytest.raises(ValueError, match="uint8"):
        psnr(torch.zeros(1, 3, 4, 4, dtype=torch.uint8), torch.zeros(1, 3, 4, 4, dtype=torch.uint8))


def test_torchmetrics_scores_equal_the_former_implementations_on_rendered_frames():
    """The numbers before the switch to torchmetrics: the former separable-filter SSIM ('valid' windows,
    float64) and MSE-based PSNR, written out here, on two rendered clips and a noisy copy of them."""
    import torch.nn.functional as F

    from rlwg.data.synthetic import SyntheticSequenceDataset

    truth = torch.stack([s["frames"] for s in SyntheticSequenceDataset("seen", "eval", 2, num_frames=3)])
    gen = torch.Generator().manual_seed(0)
    pred = (truth + 0.05 * torch.randn(truth.shape, generator=gen)).clamp(0, 1)  # (2, 3, 3, 64, 64)
    x, y = pred.double().reshape(-1, 3, 64, 64), truth.double().reshape(-1, 3, 64, 64)
    r = torch.arange(11, dtype=torch.float64) - 5
    g = torch.exp(-(r**2) / (2 * 1.5**2))
    g = g / g.sum()

    def blur(z):
        z = F.conv2d(z, g.view(1, 1, 1, 11).expand(3, 1, 1, 11), groups=3)
        return F.conv2d(z, g.view(1, 1, 11, 1).expand(3, 1, 11, 1), groups=3)

    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    before = (((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))).mean(
        dim=(1, 2, 3)
    )
    torch.testing.assert_close(ssim(pred, truth).double().reshape(-1), before, atol=1e-5, rtol=0)
    torch.testing.assert_close(ssim(pred.double(), truth.double()).reshape(-1), before, atol=1e-12, rtol=0)
    mse = (x - y).square().mean(dim=(1, 2, 3))
    torch.testing.assert_close(
        psnr(pred.double(), truth.double()).reshape(-1), 10 * torch.log10(1 / mse), rtol=1e-7, atol=0
    )
