"""One reverse step of the rectified-flow sampler: the ODE (eta = 0) and the SDE (eta > 0).

Pure functions, shared by the rollout sampler and by the GRPO update, which recomputes the current
policy's transition for a stored pair ``(x_t, x_next)``:
``mean, std = sde_transition(predict(model, x_t, t, ...), x_t, t, t_next, eta=...)`` and
``transition_log_prob(x_next, mean, std)``.

Latents are ``(N, C, T', h, w)``; the first ``num_context_frames`` latent frames are the clean
context and are held fixed (frame replacement), and log-probs cover the generated frames only.
Flow times ``t``, ``t_next`` are floats or per-sample ``(N,)`` tensors with ``t > t_next``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from rlwg.ops import gaussian_logprob

NOISE_FORMS = ("flow_grpo", "constant")
DEFAULT_NOISE_FORM = "flow_grpo"
DEFAULT_ETA = 1.0  # the sampler's default stochasticity (Flow-GRPO's); eta = 0 is the ODE


class StepOutput(NamedTuple):
    x_next: torch.Tensor  # (N, C, T', h, w) the sampled next state
    mean: torch.Tensor  # (N, C, T', h, w) the Gaussian transition's mean
    std: torch.Tensor  # (N,) its std (0 for the deterministic ODE step)
    log_prob: torch.Tensor  # (N,) log-density of x_next, mean over the generated frames' elements


def _per_sample(t, n: int, like: torch.Tensor) -> torch.Tensor:
    if isinstance(t, (int, float)):
        return torch.full((n,), float(t), dtype=torch.float32, device=like.device)  # a fill, no copy
    t = torch.as_tensor(t, dtype=torch.float32, device=like.device)
    if t.dim() == 0:
        t = t.expand(n)
    if t.shape != (n,):
        raise ValueError(f"flow times must be a float or ({n},) tensor, got shape {tuple(t.shape)}")
    return t


def _times(t, t_next, x_t: torch.Tensor, velocity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample ``(N,)`` flow times of a reverse step, checked: on the host when both are floats (the
    sampler's case, no device sync), on the tensors otherwise."""
    if x_t.ndim != 5 or velocity.shape != x_t.shape:
        raise ValueError(
            f"x_t and velocity must be latent videos (N, C, T', h, w) of one shape, "
            f"got {tuple(x_t.shape)} and {tuple(velocity.shape)}"
        )
    N = x_t.shape[0]
    host = isinstance(t, (int, float)) and isinstance(t_next, (int, float))
    ok = (1 >= t > t_next >= 0) if host else None
    t, t_next = _per_sample(t, N, x_t), _per_sample(t_next, N, x_t)
    if ok is None:
        ok = bool(((t > t_next) & (t <= 1) & (t_next >= 0)).all())
    if not ok:
        raise ValueError(
            f"a reverse step needs 1 >= t > t_next >= 0, got t={t.tolist()}, t_next={t_next.tolist()}"
        )
    return t, t_next


def _bcast(v: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return v.to(like.dtype).view(-1, 1, 1, 1, 1)  # (N, 1, 1, 1, 1)


def _hold_context(new: torch.Tensor, x_t: torch.Tensor, num_context_frames: int) -> torch.Tensor:
    n = num_context_frames
    return torch.cat([x_t[:, :, :n], new[:, :, n:]], dim=2)  # (N, C, T', h, w)


def sde_sigma(
    t: torch.Tensor, t_next: torch.Tensor, eta: float, noise_form: str = DEFAULT_NOISE_FORM
) -> torch.Tensor:
    """Diffusion coefficient ``sigma_t`` of the reverse SDE, ``(N,)``.

    ``"flow_grpo"``: ``sigma_t = eta sqrt(t / (1 - t))`` (Flow-GRPO); at ``t = 1``, where it is
    infinite, ``1 - t`` is replaced by ``1 - t_next`` (Flow-GRPO uses the schedule's second time).
    ``"constant"``: ``sigma_t = eta`` (DanceGRPO's form).
    """
    if noise_form not in NOISE_FORMS:
        raise ValueError(f"noise_form must be one of {NOISE_FORMS}, got {noise_form!r}")
    if not eta >= 0:
        raise ValueError(f"eta must be >= 0, got {eta}")
    if noise_form == "constant":
        return torch.full_like(t, float(eta))
    one_minus_t = torch.where(t < 1, 1 - t, 1 - t_next)
    return eta * torch.sqrt(t / one_minus_t)


def sde_transition(
    velocity: torch.Tensor,
    x_t: torch.Tensor,
    t,
    t_next,
    *,
    eta: float,
    noise_form: str = DEFAULT_NOISE_FORM,
    num_context_frames: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean ``(N, C, T', h, w)`` and std ``(N,)`` of the Euler-Maruyama step of the reverse SDE.

    With the rectified-flow score ``grad log p_t(x_t) = -(x_t + (1 - t) v) / t``, the reverse SDE
    with diffusion ``sigma_t`` (paper eqs. 12-14, eq. 13 in flow form) is
    ``dx = [v + sigma_t^2 / (2 t) (x_t + (1 - t) v)] dt + sigma_t dw``; over ``dt = t_next - t < 0``
    its step is Gaussian with
    ``mean = x_t + dt [v + sigma_t^2 / (2 t) (x_t + (1 - t) v)]`` and ``std = sigma_t sqrt(-dt)``.
    At ``eta = 0`` the mean is the probability-flow ODE's Euler step exactly. The context frames of
    the mean are those of ``x_t``.
    """
    t, t_next = _times(t, t_next, x_t, velocity)
    sigma = sde_sigma(t, t_next, eta, noise_form)  # (N,)
    dt = t_next - t  # (N,) negative
    eps_hat = x_t + _bcast(1 - t, x_t) * velocity  # (N, C, T', h, w), equals -t * score
    drift = velocity + _bcast(sigma**2 / (2 * t), x_t) * eps_hat  # (N, C, T', h, w)
    mean = _hold_context(x_t + _bcast(dt, x_t) * drift, x_t, num_context_frames)  # (N, C, T', h, w)
    return mean, sigma * torch.sqrt(-dt)  # (N, C, T', h, w), (N,)


def transition_log_prob(
    x_next: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, *, num_context_frames: int = 1
) -> torch.Tensor:
    """``(N,)`` log N(x_next; mean, std^2), averaged over the generated frames' elements.

    A deterministic step (``std = 0``) is a point mass with no density; it gets 0, so the policy
    ratio of such a step is 1.
    """
    n = num_context_frames
    stochastic = std > 0  # (N,)
    safe_std = torch.where(stochastic, std, torch.ones_like(std))  # (N,)
    lp = gaussian_logprob(x_next[:, :, n:], mean[:, :, n:], safe_std, reduction="mean")  # (N,)
    return torch.where(stochastic, lp, torch.zeros_like(lp))  # (N,)


def ode_step(
    velocity: torch.Tensor, x_t: torch.Tensor, t, t_next, *, num_context_frames: int = 1
) -> StepOutput:
    """Euler step of the probability-flow ODE ``dx/dt = v`` (the paper's probability-flow ODE, eq:pf-ode)."""
    N = x_t.shape[0]
    t, t_next = _times(t, t_next, x_t, velocity)
    x_next = x_t + _bcast(t_next - t, x_t) * velocity  # (N, C, T', h, w)
    x_next = _hold_context(x_next, x_t, num_context_frames)  # (N, C, T', h, w)
    zeros = torch.zeros(N, device=x_t.device, dtype=torch.float32)  # (N,)
    return StepOutput(x_next, x_next, zeros, zeros)


def sde_step(
    velocity: torch.Tensor,
    x_t: torch.Tensor,
    t,
    t_next,
    *,
    eta: float,
    noise_form: str = DEFAULT_NOISE_FORM,
    noise: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    num_context_frames: int = 1,
) -> StepOutput:
    """Sample ``x_next ~ N(mean, std^2)`` of ``sde_transition`` and return its log-prob.

    ``noise`` (standard normal, the shape of ``x_t``) makes the step reproducible; otherwise it is
    drawn from ``generator``. The log-prob treats the sample as data (detached), so its gradient
    flows through the mean and std only, as the GRPO ratio needs.
    """
    mean, std = sde_transition(
        velocity, x_t, t, t_next, eta=eta, noise_form=noise_form, num_context_frames=num_context_frames
    )
    if noise is None:
        noise = torch.randn(x_t.shape, generator=generator, device=x_t.device, dtype=x_t.dtype)
    elif noise.shape != x_t.shape:
        raise ValueError(f"noise must have the shape of x_t {tuple(x_t.shape)}, got {tuple(noise.shape)}")
    x_next = _hold_context(mean + _bcast(std, x_t) * noise, x_t, num_context_frames)  # (N, C, T', h, w)
    log_prob = transition_log_prob(x_next.detach(), mean, std, num_context_frames=num_context_frames)  # (N,)
    return StepOutput(x_next, mean, std, log_prob)
