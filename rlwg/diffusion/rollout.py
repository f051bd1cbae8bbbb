"""Rollouts of the world model: G samples per context, one batched forward per sampler step.

``predict`` is the policy's velocity for a state (frame replacement of the context + classifier-free
guidance); ``rollout`` runs the sampler and records what GRPO needs (states, Gaussian means and
stds, times, per-step log-probs, the decoded video); ``recompute_transition`` is the one
recomputation of a stored step's Gaussian transition under a (current or reference) model, with
gradients, which the GRPO update and every benchmark of it use.

Classifier-free guidance convention (Cosmos-Predict2's): ``v = v_cond + s (v_cond - v_uncond)``,
where ``v_uncond`` drops the actions; ``cfg_scale = 0`` is the plain conditional model (GRPO),
``7.0`` the paper's SFT evaluation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from rlwg.diffusion.schedule import DEFAULT_SHIFT, PAPER_NUM_STEPS, timesteps
from rlwg.diffusion.sde import DEFAULT_ETA, DEFAULT_NOISE_FORM, ode_step, sde_step, sde_transition
from rlwg.seeds import rollout_seed

CONTEXT_T = 0.0  # flow time of the clean context frame (EDM's sigma_cond ~ 0)
NUM_CONTEXT_FRAMES = 1  # x_0 is one latent frame for the pixel and the causal video autoencoders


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
    if isinstance(t, (int, float)):
        t = torch.full((N,), float(t), dtype=torch.float32, device=x_t.device)  # (N,) a fill, no copy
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


def _generator(key: tuple[int, int, int], device) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(rollout_seed(*key))


def _generators(seed: int, stream: int, indices, device) -> list[torch.Generator]:
    return [_generator((seed, stream, i), device) for i in indices]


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
    eta: float = DEFAULT_ETA,
    noise_form: str = DEFAULT_NOISE_FORM,
    cfg_scale: float = 0.0,
    same_noise: bool = True,
    seed: int | Sequence[int] | None = None,
    sde_steps: int | None = None,
) -> Trajectory:
    """Sample ``group_size`` rollouts of every context ``(B, 3, H, W)`` under its actions ``(B, T-1, 6)``.

    ``same_noise``: the rollouts of a group start from the same initial noise (the paper) and differ
    only by the SDE's per-step noise; otherwise every rollout draws its own. Each rollout's noise
    comes from its own generator seeded from ``seed`` (drawn from torch's global RNG when None), so
    a rollout does not depend on the batch it is sampled in. ``seed`` may also be one seed per
    context (a sequence of ``B`` ints): then the rollouts of context ``b`` draw exactly the noise that
    ``rollout`` of that context alone with ``seed=seed[b]`` draws, so all contexts run as one batch
    (one forward of ``B * group_size`` rollouts per step) with the per-context noise unchanged.

    ``sde_steps``: ``None`` makes every step an SDE step (when ``eta > 0``); ``k`` makes only the first
    ``k`` steps stochastic and the rest ODE steps (MixGRPO-style: all of a group's spread then comes from
    the steps that can be trained; the ODE steps have std 0 and log-prob 0). Every step draws its noise
    either way, so an SDE step's noise does not depend on ``sde_steps``.
    """
    if context_frames.ndim != 4 or context_frames.shape[1] != 3:
        raise ValueError(f"context_frames must be (B, 3, H, W), got {tuple(context_frames.shape)}")
    B, _, H, W = context_frames.shape
    if actions.ndim != 3 or actions.shape[0] != B or actions.shape[2] != 6:
        raise ValueError(f"actions must be (B, T-1, 6) with B = {B}, got {tuple(actions.shape)}")
    if group_size < 1:
        raise ValueError(f"group_size must be >= 1, got {group_size}")
    if sde_steps is not None and not (isinstance(sde_steps, int) and 1 <= sde_steps <= num_steps):
        raise ValueError(
            f"sde_steps must be None or an int in [1, num_steps = {num_steps}], got {sde_steps!r}"
        )
    if seed is None:
        seed = int(torch.randint(0, 2**62, ()).item())
    T = actions.shape[1] + 1
    N, device = B * group_size, context_frames.device
    latent_shape = model.latent_shape(T, H, W)
    if isinstance(seed, int):
        # one seed for the call: rollout n has index n among all (its group's initial noise index n // G)
        init_keys = [(seed, 0, n // group_size) if same_noise else (seed, 1, n) for n in range(N)]
        step_keys = [(seed, 2, n) for n in range(N)]
    else:
        seeds = [int(s) for s in seed]
        if len(seeds) != B:
            raise ValueError(f"seed must be an int or one seed per context ({B}), got {len(seeds)} seeds")
        # rollout j of context b: the index it has when context b is sampled alone
        init_keys = [
            (seeds[n // group_size], 0, 0) if same_noise else (seeds[n // group_size], 1, n % group_size)
            for n in range(N)
        ]
        step_keys = [(seeds[n // group_size], 2, n % group_size) for n in range(N)]

    context_latent = autoencoder.encode(context_frames[:, None])  # (B, C, 1, h, w)
    context_latent = context_latent.repeat_interleave(group_size, dim=0)  # (N, C, 1, h, w)
    actions = actions.repeat_interleave(group_size, dim=0)  # (N, T-1, 6)

    init = [_generator(key, device) for key in init_keys]
    step_gens = [_generator(key, device) for key in step_keys]
    x = torch.stack([torch.randn(latent_shape, generator=g, device=device) for g in init])  # (N, C, T', h, w)
    x = torch.cat([context_latent.to(x.dtype), x[:, :, NUM_CONTEXT_FRAMES:]], dim=2)  # (N, C, T', h, w)

    ts = timesteps(num_steps, shift, device=device)  # (S+1,)
    # the times as Python floats: the step's checks then run on the host, without a device sync per step
    t_host = ts.tolist()
    states, means, stds, log_probs = [x], [], [], []
    for k in range(num_steps):
        v = predict(
            model, x, t_host[k], context_latent, actions, cfg_scale=cfg_scale
        ).float()  # (N, C, T', h, w)
        if eta > 0:
            noise = torch.stack([torch.randn(latent_shape, generator=g, device=device) for g in step_gens])
        if eta > 0 and (sde_steps is None or k < sde_steps):
            out = sde_step(
                v,
                x,
                t_host[k],
                t_host[k + 1],
                eta=eta,
                noise_form=noise_form,
                noise=noise,
                num_context_frames=NUM_CONTEXT_FRAMES,
            )
        else:
            out = ode_step(v, x, t_host[k], t_host[k + 1], num_context_frames=NUM_CONTEXT_FRAMES)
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


def recompute_transition(
    model, trajectory: Trajectory, k: torch.Tensor | int, rows: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean ``(n, C, T', h, w)`` and std ``(n,)`` of ``p(x_{k+1} | x_k)`` under ``model`` at stored states.

    For rollouts ``rows (n,)`` (default: all ``N``) at their sampler steps ``k`` (an int, or ``(n,)``
    per rollout): the sampler's own step math (``predict`` then ``sde_transition``) at the stored
    ``states[k]``, differentiable in the model's parameters. Evaluated on the model's device; the
    GRPO log-prob of the stored next state is
    ``transition_log_prob(states[k + 1, rows], mean, std)``, its ratio to the rollout's
    ``exp(log_prob - log_probs[k, rows])``.
    """
    if trajectory.eta <= 0:
        raise ValueError(
            "recompute_transition needs a stochastic trajectory (eta > 0): an ODE step has no density"
        )
    S, N = trajectory.log_probs.shape
    if rows is None:
        rows = torch.arange(N)
    k = torch.as_tensor(k).to(torch.long).expand(rows.shape[0])  # (n,)
    if k.device.type == "cpu" and bool(((k < 0) | (k >= S)).any()):  # device indices: the caller's range
        raise ValueError(f"step indices k must lie in [0, {S}), got {k.tolist()}")
    k, rows = k.to(trajectory.states.device), rows.to(trajectory.states.device)
    device = next(model.parameters()).device
    x_t = trajectory.states[k, rows].to(device)  # (n, C, T', h, w)
    t = trajectory.timesteps.to(k.device)[k].to(device)  # (n,)
    t_next = trajectory.timesteps.to(k.device)[k + 1].to(device)  # (n,)
    context_latent = trajectory.context_latent[rows].to(device)  # (n, C, 1, h, w)
    actions = trajectory.actions[rows].to(device)  # (n, T-1, 6)
    v = predict(
        model, x_t, t, context_latent, actions, cfg_scale=trajectory.cfg_scale
    ).float()  # (n, C, T', h, w)
    return sde_transition(
        v,
        x_t,
        t,
        t_next,
        eta=trajectory.eta,
        noise_form=trajectory.noise_form,
        num_context_frames=NUM_CONTEXT_FRAMES,
    )  # (n, C, T', h, w), (n,)


def concat_trajectories(parts: Sequence[Trajectory]) -> Trajectory:
    """One Trajectory of the rollouts of several, in order (rollout dim 1 of the per-step tensors)."""
    first = parts[0]
    if len(parts) == 1:
        return first
    return Trajectory(
        states=torch.cat([p.states for p in parts], dim=1),  # (S+1, N, C, T', h, w)
        means=torch.cat([p.means for p in parts], dim=1),  # (S, N, C, T', h, w)
        stds=torch.cat([p.stds for p in parts], dim=1),  # (S, N)
        timesteps=first.timesteps,  # (S+1,)
        log_probs=torch.cat([p.log_probs for p in parts], dim=1),  # (S, N)
        video=torch.cat([p.video for p in parts]),  # (N, T, 3, H, W)
        context_latent=torch.cat([p.context_latent for p in parts]),  # (N, C, 1, h, w)
        actions=torch.cat([p.actions for p in parts]),  # (N, T-1, 6)
        group_size=first.group_size,
        eta=first.eta,
        noise_form=first.noise_form,
        cfg_scale=first.cfg_scale,
    )
