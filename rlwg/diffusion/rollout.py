"""Rollouts of the world model: G samples per context, one batched forward per sampler step.

``predict`` is the policy's velocity for a state (frame replacement of the context + classifier-free
guidance); ``rollout`` runs the sampler and records what GRPO needs (states, Gaussian means and
stds, times, per-step log-probs, the decoded video); ``step_log_prob`` recomputes one step's
log-prob of the stored next state under the current model, with gradients.

Classifier-free guidance convention (Cosmos-Predict2's): ``v = v_cond + s (v_cond - v_uncond)``,
where ``v_uncond`` drops the actions; ``cfg_scale = 0`` is the plain conditional model (GRPO),
``7.0`` the paper's SFT evaluation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from rlwg.diffusion.schedule import PAPER_NUM_STEPS, timesteps
from rlwg.diffusion.sde import ode_step, sde_step, sde_transition, transition_log_prob

CONTEXT_T = 0.0  # flow time of the clean context frame (EDM's sigma_cond ~ 0)
NUM_CONTEXT_FRAMES = 1  # x_0 is one latent frame for the pixel and the causal video autoencoders
DEFAULT_SHIFT = 3.0


@dataclass
class Trajectory:
    """A batch of ``N = B * group_size`` rollouts; rollout ``i`` belongs to context ``i // group_size``."""

    states: torch.Tensor  # (S+1, N, C, T', h, w) x at every time, states[0] the initial noise
    means: torch.Tensor  # (S, N, C, T', h, w) Gaussian mean of each transition
    stds: torch.Tensor  # (S, N) its std (0 for ODE steps)
    timesteps: torch.Tensor  # (S+1,) flow times, 1 -> 0
    log_probs: torch.Tensor  # (S, N) log-prob of states[k+1] given states[k]
    video: torch.Tensor  # (N, T, 3, H, W) decoded final state in [0, 1]
    context_latent: torch.Tensor  # (N, C, 1, h, w)
    actions: torch.Tensor  # (N, T-1, 6)
    group_size: int
    eta: float
    noise_form: str
    cfg_scale: float


def predict(
    model,
    x_t: torch.Tensor,
    t,
    context_latent: torch.Tensor,
    actions: torch.Tensor,
    *,
    cfg_scale: float = 0.0,
) -> torch.Tensor:
    """Guided velocity ``(N, C, T', h, w)`` at flow time ``t`` (float or ``(N,)``) of the generated frames."""
    N, _, Tl = x_t.shape[:3]
    t = torch.as_tensor(t, dtype=torch.float32, device=x_t.device).expand(N)  # (N,)
    sigma = t[:, None].repeat(1, Tl)  # (N, T')
    sigma[:, :NUM_CONTEXT_FRAMES] = CONTEXT_T
    if cfg_scale == 0:
        return model(x_t, sigma, context_latent, actions)  # (N, C, T', h, w)
    keep = torch.arange(2 * N, device=x_t.device) < N  # (2N,) conditional half first
    both = model(
        torch.cat([x_t, x_t]),
        torch.cat([sigma, sigma]),
        torch.cat([context_latent, context_latent]),
        torch.cat([actions, actions]),
        action_mask=keep,
    )  # (2N, C, T', h, w)
    cond, uncond = both.chunk(2)  # 2 x (N, C, T', h, w)
    return cond + cfg_scale * (cond - uncond)  # (N, C, T', h, w)


def _derived_seed(seed: int, stream: int, index: int) -> int:
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(1, np.uint64)[0] >> 1)


def _generators(seed: int, stream: int, indices, device) -> list[torch.Generator]:
    return [torch.Generator(device=device).manual_seed(_derived_seed(seed, stream, i)) for i in indices]


@torch.no_grad()
def rollout(
    model,
    autoencoder,
    context_frames: torch.Tensor,
    actions: torch.Tensor,
    group_size: int = 1,
    *,
    num_steps: int = PAPER_NUM_STEPS,
    shift: float = DEFAULT_SHIFT,
    eta: float = 0.0,
    noise_form: str = "flow_grpo",
    cfg_scale: float = 0.0,
    same_noise: bool = True,
    seed: int | None = None,
) -> Trajectory:
    """Sample ``group_size`` rollouts of every context ``(B, 3, H, W)`` under its actions ``(B, T-1, 6)``.

    ``same_noise``: the rollouts of a group start from the same initial noise (the paper) and differ
    only by the SDE's per-step noise; otherwise every rollout draws its own. Each rollout's noise
    comes from its own generator seeded from ``seed`` (drawn from torch's global RNG when None), so
    a rollout does not depend on the batch it is sampled in.
    """
    if context_frames.ndim != 4 or context_frames.shape[1] != 3:
        raise ValueError(f"context_frames must be (B, 3, H, W), got {tuple(context_frames.shape)}")
    B, _, H, W = context_frames.shape
    if actions.ndim != 3 or actions.shape[0] != B or actions.shape[2] != 6:
        raise ValueError(f"actions must be (B, T-1, 6) with B = {B}, got {tuple(actions.shape)}")
    if group_size < 1:
        raise ValueError(f"group_size must be >= 1, got {group_size}")
    if seed is None:
        seed = int(torch.randint(0, 2**62, ()).item())
    T = actions.shape[1] + 1
    N, device = B * group_size, context_frames.device
    latent_shape = model.latent_shape(T, H, W)

    context_latent = autoencoder.encode(context_frames[:, None])  # (B, C, 1, h, w)
    context_latent = context_latent.repeat_interleave(group_size, dim=0)  # (N, C, 1, h, w)
    actions = actions.repeat_interleave(group_size, dim=0)  # (N, T-1, 6)

    # Same noise: every member of group g draws its initial noise from a generator seeded by g.
    init = (
        _generators(seed, 0, (n // group_size for n in range(N)), device)
        if same_noise
        else _generators(seed, 1, range(N), device)
    )
    step_gens = _generators(seed, 2, range(N), device)
    x = torch.stack([torch.randn(latent_shape, generator=g, device=device) for g in init])  # (N, C, T', h, w)
    x = torch.cat([context_latent.to(x.dtype), x[:, :, NUM_CONTEXT_FRAMES:]], dim=2)  # (N, C, T', h, w)

    ts = timesteps(num_steps, shift, device=device)  # (S+1,)
    states, means, stds, log_probs = [x], [], [], []
    for k in range(num_steps):
        v = predict(model, x, ts[k], context_latent, actions, cfg_scale=cfg_scale).float()  # (N, C, T', h, w)
        if eta > 0:
            noise = torch.stack([torch.randn(latent_shape, generator=g, device=device) for g in step_gens])
            out = sde_step(
                v,
                x,
                ts[k],
                ts[k + 1],
                eta=eta,
                noise_form=noise_form,
                noise=noise,
                num_context_frames=NUM_CONTEXT_FRAMES,
            )
        else:
            out = ode_step(v, x, ts[k], ts[k + 1], num_context_frames=NUM_CONTEXT_FRAMES)
        x = out.x_next  # (N, C, T', h, w)
        states.append(x)
        means.append(out.mean)
        stds.append(out.std)
        log_probs.append(out.log_prob)

    return Trajectory(
        states=torch.stack(states),  # (S+1, N, C, T', h, w)
        means=torch.stack(means),  # (S, N, C, T', h, w)
        stds=torch.stack(stds),  # (S, N)
        timesteps=ts,
        log_probs=torch.stack(log_probs),  # (S, N)
        video=autoencoder.decode(x),  # (N, T, 3, H, W)
        context_latent=context_latent,
        actions=actions,
        group_size=group_size,
        eta=float(eta),
        noise_form=noise_form,
        cfg_scale=float(cfg_scale),
    )


def step_log_prob(model, trajectory: Trajectory, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The current policy's ``log_prob (N,)`` and ``mean (N, C, T', h, w)`` of step ``k``.

    The log-prob is that of the stored ``states[k+1]`` given the stored ``states[k]``.

    Differentiable in the model's parameters; the GRPO ratio is ``exp(log_prob - trajectory.log_probs[k])``.
    """
    S = trajectory.log_probs.shape[0]
    if not 0 <= k < S:
        raise ValueError(f"step index k must be in [0, {S}), got {k}")
    if trajectory.eta <= 0:
        raise ValueError("step_log_prob needs a stochastic trajectory (eta > 0): an ODE step has no density")
    x_t, x_next = trajectory.states[k], trajectory.states[k + 1]  # 2 x (N, C, T', h, w)
    t, t_next = trajectory.timesteps[k], trajectory.timesteps[k + 1]
    v = predict(
        model, x_t, t, trajectory.context_latent, trajectory.actions, cfg_scale=trajectory.cfg_scale
    ).float()  # (N, C, T', h, w)
    mean, std = sde_transition(
        v,
        x_t,
        t,
        t_next,
        eta=trajectory.eta,
        noise_form=trajectory.noise_form,
        num_context_frames=NUM_CONTEXT_FRAMES,
    )  # (N, C, T', h, w), (N,)
    log_prob = transition_log_prob(x_next, mean, std, num_context_frames=NUM_CONTEXT_FRAMES)  # (N,)
    return log_prob, mean
