"""The pure math of one GRPO update (paper 3.3, eq. 10; appendix "GRPO Post-Training").

Per trained diffusion step ``t`` and rollout ``i``: the likelihood ratio ``rho_{t,i}`` of the stored
next state under the current and the old (rollout-time) policy, the clipped surrogate of eq. 10,
the Gaussian KL of the current transition to the frozen reference one, and the diagnostics that are
logged (approximate KL, clip fraction). Log-probs are the per-element mean of the Gaussian
transition density (``rlwg.ops.gaussian_logprob(..., reduction="mean")``); the KL uses the same
reduction so that ``beta`` weighs the two on one scale.

Every function here is pure and batched over rollouts ``N``; the LightningModule wires them.
"""

from __future__ import annotations

import torch

__all__ = [
    "approx_kl",
    "clip_fraction",
    "clipped_surrogate",
    "gaussian_mean_kl",
    "likelihood_ratio",
    "num_trained_steps",
    "trained_steps",
]


def likelihood_ratio(log_prob: torch.Tensor, old_log_prob: torch.Tensor) -> torch.Tensor:
    """``rho = exp(log pi_theta(x_{t-1} | x_t) - log pi_old(x_{t-1} | x_t))``, ``(N,)``."""
    if log_prob.shape != old_log_prob.shape:
        raise ValueError(
            f"log_prob {tuple(log_prob.shape)} and old_log_prob {tuple(old_log_prob.shape)} must match"
        )
    return torch.exp(log_prob - old_log_prob)  # (N,)


def clipped_surrogate(
    ratio: torch.Tensor, advantages: torch.Tensor, *, clip_range: float, adv_clip_max: float | None = None
) -> torch.Tensor:
    """Per-rollout GRPO loss ``-min(rho A, clip(rho, 1 - eps, 1 + eps) A)`` (eq. 10, negated), ``(N,)``.

    ``adv_clip_max`` bounds ``|A|`` first (the normalised advantage can be large in a group whose
    rewards barely differ, appendix "Failure Modes"); ``None`` leaves it unbounded.
    """
    if ratio.shape != advantages.shape:
        raise ValueError(f"ratio {tuple(ratio.shape)} and advantages {tuple(advantages.shape)} must match")
    if not clip_range > 0:
        raise ValueError(f"clip_range must be > 0, got {clip_range}")
    A = advantages.to(ratio.dtype)
    if adv_clip_max is not None:
        if not adv_clip_max > 0:
            raise ValueError(f"adv_clip_max must be > 0 or None, got {adv_clip_max}")
        A = A.clamp(-adv_clip_max, adv_clip_max)
    unclipped = ratio * A  # (N,)
    clipped = ratio.clamp(1.0 - clip_range, 1.0 + clip_range) * A  # (N,)
    return -torch.minimum(unclipped, clipped)  # eq. 10


def gaussian_mean_kl(mean: torch.Tensor, ref_mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """``KL(N(mu_theta, s^2) || N(mu_ref, s^2)) = ||mu_theta - mu_ref||^2 / (2 s^2)``, element mean, ``(N,)``.

    Both transitions share the sampler's ``std`` (it depends on the step only), so the KL reduces to
    the squared distance of the means. ``std`` broadcasts against ``mean``: a scalar, ``(N,)`` or the
    full shape.
    """
    if mean.shape != ref_mean.shape:
        raise ValueError(f"mean {tuple(mean.shape)} and ref_mean {tuple(ref_mean.shape)} must match")
    if mean.ndim < 1:
        raise ValueError("mean must have a leading rollout dimension N")
    std = torch.as_tensor(std, dtype=mean.dtype, device=mean.device)
    if std.ndim == 1 and mean.ndim > 1:
        std = std.reshape(-1, *([1] * (mean.ndim - 1)))  # (N, 1, ...)
    per_element = (mean - ref_mean) ** 2 / (2.0 * std**2)  # (N, ...)
    return per_element.flatten(1).mean(dim=1) if mean.ndim > 1 else per_element  # (N,)


def approx_kl(log_prob: torch.Tensor, old_log_prob: torch.Tensor) -> torch.Tensor:
    """``0.5 E[(log pi_theta - log pi_old)^2]``, the second-order estimate of ``KL(old || theta)``, scalar."""
    return 0.5 * ((log_prob - old_log_prob) ** 2).mean()


def clip_fraction(ratio: torch.Tensor, clip_range: float) -> torch.Tensor:
    """Share of ratios outside ``[1 - eps, 1 + eps]`` (where the surrogate's gradient is cut), scalar."""
    return ((ratio - 1.0).abs() > clip_range).to(torch.float32).mean()


def num_trained_steps(num_steps: int, timestep_fraction: float) -> int:
    """How many of the ``num_steps`` sampler steps are trained: ``round(fraction * num_steps)``, at least 1.

    The paper trains the first 60 % of 35 steps, i.e. 21 (Table 5).
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if not 0.0 < timestep_fraction <= 1.0:
        raise ValueError(f"timestep_fraction must lie in (0, 1], got {timestep_fraction}")
    return max(1, min(num_steps, int(timestep_fraction * num_steps + 0.5)))


def trained_steps(
    num_steps: int,
    timestep_fraction: float,
    num_rollouts: int,
    *,
    selection: str = "first",
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Indices of the trained sampler steps per rollout, ``(N, S_train)`` int64, ascending per row.

    ``"first"``: the first ``S_train`` steps (the noisiest, which shape the scene's content; paper
    I2), identical for every rollout. ``"random"``: an independent random subset of ``S_train``
    steps per rollout, drawn from ``generator``.
    """
    k = num_trained_steps(num_steps, timestep_fraction)
    if selection == "first":
        return torch.arange(k).expand(num_rollouts, k).clone()  # (N, S_train)
    if selection == "random":
        scores = torch.rand(num_rollouts, num_steps, generator=generator)  # (N, S)
        return scores.argsort(dim=1)[:, :k].sort(dim=1).values  # (N, S_train)
    raise ValueError(f"selection must be 'first' or 'random', got {selection!r}")
