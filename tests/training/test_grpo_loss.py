"""The pure functions of the GRPO update against hand-written float64 references."""

import math

import numpy as np
import pytest
import torch

from rlwg.training.grpo_loss import (
    approx_kl,
    clip_fraction,
    clipped_surrogate,
    gaussian_mean_kl,
    kl_std,
    likelihood_ratio,
    num_trained_steps,
    trained_steps,
)


def _surrogate_reference(ratio, adv, eps, adv_clip):
    out = []
    for r, a in zip(ratio.tolist(), adv.tolist()):
        if adv_clip is not None:
            a = max(-adv_clip, min(adv_clip, a))
        rc = max(1 - eps, min(1 + eps, r))
        out.append(-min(r * a, rc * a))
    return np.array(out)


@pytest.mark.parametrize("adv_clip", [None, 1.5])
def test_clipped_surrogate_matches_reference(adv_clip):
    g = torch.Generator().manual_seed(1)
    ratio = torch.exp(0.3 * torch.randn(64, generator=g, dtype=torch.float64))
    adv = 2.0 * torch.randn(64, generator=g, dtype=torch.float64)
    got = clipped_surrogate(ratio, adv, clip_range=0.1, adv_clip_max=adv_clip)
    np.testing.assert_allclose(got.numpy(), _surrogate_reference(ratio, adv, 0.1, adv_clip), rtol=1e-12)


def test_surrogate_gradient_matches_reference():
    # d/dlogp of -min(rho A, clip(rho) A): -rho A inside the trust region or where the unclipped
    # branch is the smaller one, 0 where the clipped branch is active.
    g = torch.Generator().manual_seed(2)
    logp_old = torch.randn(200, generator=g, dtype=torch.float64)
    logp = (logp_old + 0.2 * torch.randn(200, generator=g, dtype=torch.float64)).requires_grad_()
    adv = torch.randn(200, generator=g, dtype=torch.float64)
    eps = 0.05
    loss = clipped_surrogate(likelihood_ratio(logp, logp_old), adv, clip_range=eps)
    loss.sum().backward()
    rho = torch.exp(logp.detach() - logp_old).numpy()
    a = adv.numpy()
    active = ((a >= 0) & (rho < 1 + eps)) | ((a < 0) & (rho > 1 - eps))
    want = np.where(active, -rho * a, 0.0)
    np.testing.assert_allclose(logp.grad.numpy(), want, rtol=1e-12, atol=1e-15)


def test_ratio_is_one_and_kl_zero_at_identity():
    logp = torch.randn(8)
    assert torch.equal(likelihood_ratio(logp, logp.clone()), torch.ones(8))
    mean = torch.randn(8, 3, 2, 4, 4)
    assert torch.equal(gaussian_mean_kl(mean, mean.clone(), torch.tensor(0.3)), torch.zeros(8))
    assert approx_kl(logp, logp.clone()).item() == 0.0
    assert clip_fraction(torch.ones(8), 1e-4).item() == 0.0


def test_gaussian_mean_kl_matches_closed_form_and_naive_kl():
    g = torch.Generator().manual_seed(3)
    mu = torch.randn(4, 2, 3, 5, generator=g, dtype=torch.float64)
    mu_ref = torch.randn(4, 2, 3, 5, generator=g, dtype=torch.float64)
    std = torch.tensor([0.5, 1.0, 0.1, 2.0], dtype=torch.float64)
    got = gaussian_mean_kl(mu, mu_ref, std)
    for n in range(4):
        # the KL of two Gaussians of one variance, element by element, averaged over elements
        s2 = std[n].item() ** 2
        terms = [
            math.log(1.0) + (s2 + (a - b) ** 2) / (2 * s2) - 0.5
            for a, b in zip(mu[n].flatten().tolist(), mu_ref[n].flatten().tolist())
        ]
        assert got[n].item() == pytest.approx(sum(terms) / len(terms), rel=1e-12)
    # a scalar std broadcasts
    np.testing.assert_allclose(
        gaussian_mean_kl(mu, mu_ref, torch.tensor(0.7, dtype=torch.float64)).numpy(),
        (((mu - mu_ref) ** 2) / (2 * 0.49)).flatten(1).mean(1).numpy(),
        rtol=1e-12,
    )


def test_approx_kl_and_clip_fraction_reference():
    logp = torch.tensor([0.0, 0.1, -0.2, 0.3], dtype=torch.float64)
    old = torch.tensor([0.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    assert approx_kl(logp, old).item() == pytest.approx(0.5 * (0.01 + 0.04 + 0.09) / 4)
    ratio = torch.exp(logp - old)
    assert clip_fraction(ratio, 0.15).item() == pytest.approx(2 / 4)


def test_trained_steps_paper_and_random():
    assert num_trained_steps(35, 0.6) == 21  # Table 5: 21 of 35
    assert num_trained_steps(10, 0.6) == 6
    assert num_trained_steps(3, 0.01) == 1
    first = trained_steps(35, 0.6, 4)
    assert first.shape == (4, 21) and torch.equal(first[2], torch.arange(21))
    rnd = trained_steps(10, 0.5, 6, selection="random", generator=torch.Generator().manual_seed(0))
    assert rnd.shape == (6, 5)
    for row in rnd.tolist():
        assert row == sorted(set(row)) and all(0 <= i < 10 for i in row)
    again = trained_steps(10, 0.5, 6, selection="random", generator=torch.Generator().manual_seed(0))
    assert torch.equal(rnd, again)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: clipped_surrogate(torch.ones(3), torch.ones(4), clip_range=0.1), "must match"),
        (lambda: likelihood_ratio(torch.ones(3), torch.ones(2)), "must match"),
        (lambda: trained_steps(10, 0.5, 2, selection="last"), "selection"),
    ],
)
def test_bad_input_raises(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_flow_grpo_kl_form_is_flow_grpos_formula_and_dt_times_the_exact_kl():
    """Flow-GRPO's kl_loss: mean((mu - mu_ref)^2) / (2 std_dev_t^2), std_dev_t = eta sqrt(t / (1 - t)),
    written out here in float64 from the schedule; the exact KL of the transitions divides by
    (std_dev_t sqrt(|dt|))^2, so it is the flow form over |dt|."""
    from rlwg.diffusion import sde_sigma, timesteps

    g = torch.Generator().manual_seed(0)
    ts = timesteps(10, 3.0).double()
    eta = 0.7
    for k in (0, 3, 8):
        t, t_next = float(ts[k]), float(ts[k + 1])
        std_dev_t = eta * math.sqrt(t / (1 - (t if t < 1 else t_next)))
        mu, mu_ref = (
            torch.randn(3, 4, 5, 2, 2, generator=g, dtype=torch.float64),
            torch.randn(3, 4, 5, 2, 2, generator=g, dtype=torch.float64),
        )
        flow = ((mu - mu_ref) ** 2).mean(dim=(1, 2, 3, 4)) / (2 * std_dev_t**2)
        sigma = sde_sigma(torch.tensor([t]), torch.tensor([t_next]), eta).double()
        std = (sigma * math.sqrt(t - t_next)).expand(3)  # the transition std
        dt = torch.full((3,), t_next - t, dtype=torch.float64)
        got_flow = gaussian_mean_kl(mu, mu_ref, kl_std(std, dt, "flow_grpo"))
        got_exact = gaussian_mean_kl(mu, mu_ref, kl_std(std, dt, "transition"))
        torch.testing.assert_close(got_flow, flow, rtol=1e-6, atol=0)
        torch.testing.assert_close(got_exact, flow / (t - t_next), rtol=1e-6, atol=0)
    with pytest.raises(ValueError, match="kl_form"):
        kl_std(std, dt, "exact")


def test_the_step_loss_settings_are_checked_where_they_are_options():
    """``GRPOStepLoss`` takes ``UpdateOptions``' and ``AdvantageOptions``' values, which those check."""
    from rlwg.training.grpo_options import AdvantageOptions, UpdateOptions

    for build, match in [
        (lambda: UpdateOptions(clip_range=0.0), "clip_range"),
        (lambda: UpdateOptions(kl_beta=float("nan")), "kl_beta"),
        (lambda: UpdateOptions(kl_form="exact"), "kl_form"),
        (lambda: AdvantageOptions(clip_max=0.0), "clip_max"),
        (lambda: UpdateOptions(timestep_fraction=1.5), "timestep_fraction"),
    ]:
        with pytest.raises(ValueError, match=match):
            build()
