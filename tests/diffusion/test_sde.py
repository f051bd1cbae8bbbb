import math

import numpy as np
import pytest
import torch

from rlwg.diffusion import (
    NOISE_FORMS,
    add_noise,
    ode_step,
    sde_sigma,
    sde_step,
    sde_transition,
    timesteps,
    transition_log_prob,
    velocity_target,
)


def _state(N=3, C=2, T=4, h=5, w=6, dtype=torch.float32):
    return torch.randn(N, C, T, h, w, dtype=dtype), torch.randn(N, C, T, h, w, dtype=dtype)


def test_timesteps_endpoints_monotone_and_shift_formula():
    for shift in (1.0, 3.0):
        ts = timesteps(10, shift)
        assert ts.shape == (11,) and ts[0] == 1 and ts[-1] == 0
        assert (ts[1:] < ts[:-1]).all()
        u = np.linspace(1, 0, 11)
        np.testing.assert_allclose(ts.numpy(), shift * u / (1 + (shift - 1) * u), rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="num_steps"):
        timesteps(0)


def test_add_noise_and_velocity_target():
    x0, eps = _state()
    t = torch.rand(3, 4)
    xt = add_noise(x0, eps, t)
    ref = (1 - t[:, None, :, None, None]) * x0 + t[:, None, :, None, None] * eps
    torch.testing.assert_close(xt, ref)
    # the velocity is d x_t / d t
    torch.testing.assert_close(
        add_noise(x0, eps, t + 1e-3) - xt, 1e-3 * velocity_target(x0, eps), atol=1e-5, rtol=0
    )


@pytest.mark.parametrize("noise_form", NOISE_FORMS)
@pytest.mark.parametrize("t, t_next", [(0.8, 0.7), (1.0, 0.9), (0.05, 0.0)])
def test_log_prob_of_own_sample_equals_independent_gaussian_density(noise_form, t, t_next):
    x, v = _state()
    out = sde_step(v, x, t, t_next, eta=0.7, noise_form=noise_form)
    # independent float64 density over the generated frames (frame 0 is the held context)
    d = (out.x_next - out.mean)[:, :, 1:].double().numpy()
    s = out.std.double().numpy()[:, None]
    flat = d.reshape(d.shape[0], -1)
    ref = (-(flat**2) / (2 * s**2) - np.log(s) - 0.5 * math.log(2 * math.pi)).mean(axis=1)
    np.testing.assert_allclose(out.log_prob.numpy(), ref, rtol=1e-5)
    torch.testing.assert_close(transition_log_prob(out.x_next, out.mean, out.std), out.log_prob)


@pytest.mark.parametrize("noise_form", NOISE_FORMS)
def test_sde_mean_and_std_match_the_formula_in_float64(noise_form):
    x, v = _state(dtype=torch.float64)
    t, tn, eta = 0.6, 0.45, 0.8
    mean, std = sde_transition(v, x, t, tn, eta=eta, noise_form=noise_form)
    sig = eta * math.sqrt(t / (1 - t)) if noise_form == "flow_grpo" else eta
    score = -(x + (1 - t) * v) / t
    ref_mean = x + (tn - t) * (v - 0.5 * sig**2 * score)
    ref_mean[:, :, 0] = x[:, :, 0]
    torch.testing.assert_close(mean, ref_mean.to(mean.dtype), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(std, torch.full((3,), sig * math.sqrt(t - tn)), rtol=1e-6, atol=0)


def test_flow_grpo_sigma_uses_one_minus_t_next_at_t_equal_one():
    t, tn = torch.tensor([1.0, 0.5]), torch.tensor([0.9, 0.4])
    torch.testing.assert_close(sde_sigma(t, tn, 0.5), torch.tensor([0.5 * math.sqrt(1 / 0.1), 0.5]))
    torch.testing.assert_close(sde_sigma(t, tn, 0.5, "constant"), torch.tensor([0.5, 0.5]))


@pytest.mark.parametrize("noise_form", NOISE_FORMS)
def test_eta_zero_sde_step_equals_ode_step_exactly(noise_form):
    x, v = _state()
    for t, tn in [(1.0, 0.8), (0.5, 0.3), (0.1, 0.0)]:
        sde = sde_step(v, x, t, tn, eta=0.0, noise_form=noise_form)
        ode = ode_step(v, x, t, tn)
        assert torch.equal(sde.x_next, ode.x_next) and torch.equal(sde.mean, ode.mean)
        assert torch.equal(sde.std, torch.zeros(3)) and torch.equal(sde.log_prob, torch.zeros(3))
        ref = x + (tn - t) * v
        ref[:, :, 0] = x[:, :, 0]
        torch.testing.assert_close(ode.x_next, ref)


def test_context_frame_is_held_fixed():
    x, v = _state()
    out = sde_step(v, x, 0.7, 0.6, eta=1.0)
    assert torch.equal(out.x_next[:, :, 0], x[:, :, 0]) and torch.equal(out.mean[:, :, 0], x[:, :, 0])
    assert not torch.equal(out.x_next[:, :, 1:], x[:, :, 1:])


def test_log_prob_gradient_flows_through_the_mean_only():
    x, v = _state()
    v.requires_grad_(True)
    out = sde_step(v, x, 0.7, 0.6, eta=1.0)
    out.log_prob.sum().backward()
    assert v.grad is not None and v.grad[:, :, 1:].abs().sum() > 0


@pytest.mark.parametrize("eta, noise_form", [(0.0, "flow_grpo"), (0.7, "flow_grpo"), (0.5, "constant")])
def test_sampler_transports_gaussian_data_marginals_exactly(eta, noise_form):
    # Data x_0 ~ N(m, s^2): the exact velocity field is known in closed form, and the sampler,
    # ODE or SDE, must carry N(0, 1) at t = 1 to the marginals N((1 - t) m, (1 - t)^2 s^2 + t^2).
    torch.manual_seed(0)
    m, s = 0.5, 0.3

    def velocity(x, t):
        var = (1 - t) ** 2 * s**2 + t**2
        x0_hat = m + (1 - t) * s**2 / var * (x - (1 - t) * m)
        return (x - x0_hat) / t  # = eps_hat - x0_hat

    x = torch.randn(1, 1, 2, 128, 128, dtype=torch.float64)
    ts = timesteps(200, 1.0, dtype=torch.float64)
    checked = 0
    for k in range(200):
        t, tn = float(ts[k]), float(ts[k + 1])
        x = sde_step(velocity(x, t), x, t, tn, eta=eta, noise_form=noise_form).x_next
        if abs(tn - 0.5) < 1e-9 or tn == 0.0:
            gen = x[:, :, 1:]
            std = math.sqrt((1 - tn) ** 2 * s**2 + tn**2)
            assert abs(gen.mean().item() - (1 - tn) * m) < 0.02
            assert abs(gen.std().item() - std) < 0.03 * max(std, 0.3)
            checked += 1
    assert checked == 2


def test_bad_step_inputs_raise():
    x, v = _state()
    with pytest.raises(ValueError, match="t > t_next"):
        sde_step(v, x, 0.3, 0.5, eta=1.0)
    with pytest.raises(ValueError, match="noise_form"):
        sde_step(v, x, 0.5, 0.3, eta=1.0, noise_form="vp")
    with pytest.raises(ValueError, match="eta"):
        sde_step(v, x, 0.5, 0.3, eta=-1.0)
    with pytest.raises(ValueError, match="same shape|one shape"):
        ode_step(v[:, :, :2], x, 0.5, 0.3)
