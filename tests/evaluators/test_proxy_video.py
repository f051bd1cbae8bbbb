"""ProxyVideoQuality ranks a clean render above the same clip corrupted, monotonically in the strength."""

import pytest
import torch

from rlwg.data.synthetic import sample_sequence
from rlwg.evaluators.corruptions import flicker, gaussian_blur, gaussian_noise
from rlwg.evaluators.proxy_video import ProxyVideoQuality, gradient_energy, noise_sigma


@pytest.fixture(scope="module")
def clips():
    """Two true renders (seen and unseen families), 13 frames at 64 x 64."""
    seqs = [sample_sequence(r, "eval", 0) for r in ("seen", "unseen")]
    return torch.stack([s["frames"] for s in seqs])  # (2, 13, 3, 64, 64)


def _generated_only(video, fn):
    """Corrupt frames 1..T-1 (the generated part); frame 0, the context x_0, stays clean."""
    out = video.clone()
    out[:, 1:] = fn(video[:, 1:])
    return out


def _score(video):
    s = ProxyVideoQuality()(video)
    return 0.5 * s.s_vis + 0.5 * s.s_mot  # r_v with alpha = beta = 0.5


@pytest.mark.parametrize(
    "name, corrupt, levels",
    [
        (
            "noise",
            lambda v, s: gaussian_noise(v, s, generator=torch.Generator().manual_seed(0)),
            [0.01, 0.03, 0.06, 0.1, 0.2],
        ),
        ("blur", gaussian_blur, [0.5, 0.8, 1.2, 1.8, 2.5]),
        ("flicker", None, [0.01, 0.03, 0.06, 0.1, 0.2]),
    ],
)
def test_rank_is_monotonic_in_corruption_strength(clips, name, corrupt, levels):
    scores = [_score(clips)]
    for level in levels:
        if name == "flicker":
            scores.append(_score(flicker(clips, level)))  # flicker() leaves frame 0 alone itself
        else:
            scores.append(_score(_generated_only(clips, lambda v, s=level: corrupt(v, s))))
    scores = torch.stack(scores)  # (levels + 1, B)
    assert (scores[1:] < scores[:-1]).all(), f"{name}: {scores.T}"
    assert ((scores > 0) & (scores <= 1)).all()


def test_a_static_copy_of_the_context_is_perfect():
    x0 = torch.rand(1, 1, 3, 32, 32)
    s = ProxyVideoQuality()(x0.expand(1, 5, 3, 32, 32).contiguous())
    assert torch.allclose(s.s_vis, torch.ones(1)) and torch.allclose(s.s_mot, torch.ones(1))


def test_noise_estimator_recovers_white_noise_sigma_and_compensates_gradient_energy():
    flat = torch.full((4, 128, 128), 0.5)
    for sigma in (0.01, 0.05, 0.1):
        noisy = flat + sigma * torch.randn_like(flat)
        assert torch.allclose(noise_sigma(noisy), torch.full((4,), sigma), rtol=0.05)
        assert (gradient_energy(noisy, noise_sigma(noisy)) < 0.1 * 4 * sigma**2).all()


def test_needs_three_frames():
    with pytest.raises(ValueError, match="3 frames"):
        ProxyVideoQuality()(torch.rand(1, 2, 3, 8, 8))
