import pytest
import torch

from rlwg.diffusion import predict, recompute_transition, rollout, transition_log_prob
from rlwg.models import ActionDiT, PixelAutoencoder


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(3)
    m = ActionDiT(patch_size=4, dim=32, depth=2, heads=2)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0, 0.05)
    return m.eval()


def _batch(B=2, T=5, H=16, W=16):
    g = torch.Generator().manual_seed(7)
    return torch.rand(B, 3, H, W, generator=g), torch.randn(B, T - 1, 6, generator=g) * 0.2


def test_trajectory_shapes_and_context_frame(model):
    frames, actions = _batch()
    tr = rollout(model, PixelAutoencoder(), frames, actions, 3, num_steps=4, eta=0.5, seed=0)
    assert tr.states.shape == (5, 6, 3, 5, 16, 16) and tr.means.shape == (4, 6, 3, 5, 16, 16)
    assert tr.stds.shape == (4, 6) and tr.log_probs.shape == (4, 6) and tr.timesteps.shape == (5,)
    assert tr.video.shape == (6, 5, 3, 16, 16)
    ctx = (frames * 2 - 1).repeat_interleave(3, 0)
    for k in range(5):
        torch.testing.assert_close(tr.states[k, :, :, 0], ctx)
    torch.testing.assert_close(tr.video[:, 0], frames.repeat_interleave(3, 0))
    assert torch.isfinite(tr.log_probs).all() and (tr.stds > 0).all()


def test_same_noise_groups_identical_at_eta_zero_and_differ_at_eta_positive(model):
    frames, actions = _batch()
    ae = PixelAutoencoder()
    ode = rollout(model, ae, frames, actions, 3, num_steps=3, eta=0.0, seed=1)
    for g in range(2):
        for i in range(1, 3):
            assert torch.equal(ode.video[3 * g], ode.video[3 * g + i])
    assert not torch.equal(ode.video[0], ode.video[3])
    sde = rollout(model, ae, frames, actions, 3, num_steps=3, eta=0.7, seed=1)
    assert torch.equal(sde.states[0, 0], sde.states[0, 1])  # same initial noise in a group
    assert not torch.allclose(sde.video[0], sde.video[1])
    indep = rollout(model, ae, frames, actions, 3, num_steps=3, eta=0.0, seed=1, same_noise=False)
    assert not torch.allclose(indep.video[0], indep.video[1])


def test_rollouts_are_reproducible_and_independent_of_the_batch(model):
    frames, actions = _batch()
    ae = PixelAutoencoder()
    a = rollout(model, ae, frames, actions, 2, num_steps=3, eta=0.7, seed=5)
    b = rollout(model, ae, frames, actions, 2, num_steps=3, eta=0.7, seed=5)
    assert torch.equal(a.states, b.states)
    first = rollout(model, ae, frames[:1], actions[:1], 2, num_steps=3, eta=0.7, seed=5)
    torch.testing.assert_close(first.states, a.states[:, :2], atol=1e-5, rtol=1e-5)
    c = rollout(model, ae, frames, actions, 2, num_steps=3, eta=0.7, seed=6)
    assert not torch.allclose(a.states[-1], c.states[-1])


@pytest.mark.parametrize("same_noise", [True, False])
def test_one_seed_per_context_batches_the_contexts_with_their_own_noise(model, same_noise):
    frames, actions = _batch()
    ae = PixelAutoencoder()
    kw = dict(num_steps=3, eta=0.7, same_noise=same_noise)
    both = rollout(model, ae, frames, actions, 3, seed=[11, 29], **kw)
    alone = [
        rollout(model, ae, frames[b : b + 1], actions[b : b + 1], 3, seed=s, **kw)
        for b, s in enumerate((11, 29))
    ]
    # the same noise as each context sampled alone; only the batched forward's summation order differs
    torch.testing.assert_close(both.states[0], torch.cat([a.states[0] for a in alone]), atol=0, rtol=0)
    torch.testing.assert_close(both.states, torch.cat([a.states for a in alone], dim=1), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(
        both.log_probs, torch.cat([a.log_probs for a in alone], dim=1), atol=1e-5, rtol=1e-5
    )
    with pytest.raises(ValueError, match="one seed per context"):
        rollout(model, ae, frames, actions, 3, seed=[1], **kw)


@pytest.mark.parametrize("cfg_scale", [0.0, 2.0])
def test_recompute_transition_recomputes_the_stored_log_probs(model, cfg_scale):
    frames, actions = _batch()
    tr = rollout(model, PixelAutoencoder(), frames, actions, 2, num_steps=3, eta=0.8, cfg_scale=cfg_scale)
    for k in range(3):
        mean, std = recompute_transition(model, tr, k)
        lp = transition_log_prob(tr.states[k + 1], mean, std)
        torch.testing.assert_close(lp, tr.log_probs[k], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(mean, tr.means[k], atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(std, tr.stds[k], atol=1e-6, rtol=1e-6)
    # per-rollout steps and a subset of rows: each row's own step
    rows, ks = torch.tensor([3, 0]), torch.tensor([2, 1])
    mean, _ = recompute_transition(model, tr, ks, rows)
    torch.testing.assert_close(mean, torch.stack([tr.means[2, 3], tr.means[1, 0]]), atol=1e-5, rtol=1e-5)
    mean, std = recompute_transition(model, tr, 0)
    lp = transition_log_prob(tr.states[1], mean, std)
    lp.sum().backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
    model.zero_grad(set_to_none=True)


class _ConstantModel(torch.nn.Module):
    """Velocity 1 with actions, 3 without: guidance must give cond + s (cond - uncond)."""

    def forward(self, x_t, sigma, context_latent, actions, *, action_mask=None):
        keep = torch.ones(x_t.shape[0], dtype=torch.bool) if action_mask is None else action_mask
        return torch.where(keep[:, None, None, None, None], 1.0, 3.0).expand_as(x_t).clone()


def test_classifier_free_guidance_convention():
    m = _ConstantModel()
    x = torch.zeros(2, 3, 5, 4, 4)
    ctx, actions = torch.zeros(2, 3, 1, 4, 4), torch.zeros(2, 4, 6)
    assert torch.equal(predict(m, x, 0.5, ctx, actions, cfg_scale=0.0), torch.ones_like(x))
    torch.testing.assert_close(
        predict(m, x, 0.5, ctx, actions, cfg_scale=7.0), torch.full_like(x, 1 + 7 * (1 - 3))
    )


def test_rollout_rejects_bad_inputs(model):
    frames, actions = _batch()
    ae = PixelAutoencoder()
    with pytest.raises(ValueError, match="context_frames"):
        rollout(model, ae, frames[:, :2], actions)
    with pytest.raises(ValueError, match="actions"):
        rollout(model, ae, frames, actions[:1])
    with pytest.raises(ValueError, match="group_size"):
        rollout(model, ae, frames, actions, 0)
    tr = rollout(model, ae, frames, actions, 1, num_steps=2, eta=0.0)
    with pytest.raises(ValueError, match="eta > 0"):
        recompute_transition(model, tr, 0)
    stochastic = rollout(model, ae, frames, actions, 1, num_steps=2, eta=0.5)
    with pytest.raises(ValueError, match="step indices"):
        recompute_transition(model, stochastic, 2)


def test_sde_steps_noise_only_the_first_steps(model):
    """``sde_steps = 2`` of 4: the first two steps are the full SDE rollout's own (same noise), the last two
    are ODE Euler steps (std 0, log-prob 0, next state = mean = x + dt v); ``sde_steps = num_steps`` is the
    plain SDE rollout bit for bit."""
    frames, actions = _batch()
    ae = PixelAutoencoder()
    full = rollout(model, ae, frames, actions, 2, num_steps=4, eta=0.8, seed=5)
    mixed = rollout(model, ae, frames, actions, 2, num_steps=4, eta=0.8, seed=5, sde_steps=2)
    assert torch.equal(mixed.states[:3], full.states[:3])
    assert (mixed.stds[:2] > 0).all() and (mixed.stds[2:] == 0).all() and (mixed.log_probs[2:] == 0).all()
    for k in (2, 3):
        v = predict(model, mixed.states[k], float(mixed.timesteps[k]), mixed.context_latent, mixed.actions)
        dt = float(mixed.timesteps[k + 1] - mixed.timesteps[k])
        expected = mixed.states[k] + dt * v
        torch.testing.assert_close(mixed.states[k + 1][:, :, 1:], expected[:, :, 1:])
        torch.testing.assert_close(mixed.states[k + 1][:, :, :1], mixed.states[k][:, :, :1])
    assert not torch.allclose(mixed.video, full.video)
    same = rollout(model, ae, frames, actions, 2, num_steps=4, eta=0.8, seed=5, sde_steps=4)
    assert torch.equal(same.video, full.video)
    with pytest.raises(ValueError, match="sde_steps"):
        rollout(model, ae, frames, actions, 2, num_steps=4, eta=0.8, seed=5, sde_steps=5)
