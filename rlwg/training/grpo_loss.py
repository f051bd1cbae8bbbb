"""The pure math of one GRPO update (paper 3.3, eq. 11; appendix "GRPO Post-Training").

Per trained diffusion step ``t`` and rollout ``i``: the likelihood ratio ``rho_{t,i}`` of the stored
next state under the current and the old (rollout-time) policy, the clipped surrogate of eq. 11,
the Gaussian KL of the current transition to the frozen reference one, and the diagnostics that are
logged (approximate KL, clip fraction). Log-probs are the per-element mean of the Gaussian
transition density (``rlwg.ops.gaussian_logprob(..., reduction="mean")``); the KL uses the same
reduction so that ``beta`` weighs the two on one scale.

Every function here is pure and batched over rollouts ``N``; :class:`GRPOStepLoss` puts them together
into the loss of one trained step, the one callable that ``GRPOModule`` and every benchmark of the
update call. Their settings are checked where they are options (``rlwg.training.grpo_options``:
``update.clip_range``, ``update.kl_beta``, ``update.kl_form``, ``update.timestep_fraction``,
``advantage.clip_max``), not again here.

The KL term's scale (``kl_form``). Both transitions are Gaussians with the sampler's std
``s = sigma_t sqrt(|dt|)``, so ``KL(N(mu_theta, s^2) || N(mu_ref, s^2)) = ||mu_theta - mu_ref||^2 / (2 s^2)``:

- ``"transition"``: that exact KL of the two one-step transition densities (per element mean);
- ``"flow_grpo"``: Flow-GRPO's ``kl_loss`` (``train_sd3.py``), which divides by ``2 sigma_t^2`` with no
  ``dt``: ``|dt|`` times the exact KL. On the paper's 35-step shift-3 schedule ``1 / |dt|`` is 39-103 over
  the 21 trained steps (12-28 over the first 6 of a 10-step one), so a ``beta`` taken from Flow-GRPO
  (0.04) weighs the KL that many times harder under ``"transition"`` than it does there.

``beta_transition = beta_flow_grpo * |dt|`` gives the same term; ``kl_beta`` always multiplies the form
chosen, and both forms are logged.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from rlwg.diffusion.rollout import NUM_CONTEXT_FRAMES, Trajectory, recompute_transition
from rlwg.diffusion.sde import transition_log_prob

KL_FORMS = ("transition", "flow_grpo")

__all__ = [
    "KL_FORMS",
    "GRPOStepLoss",
    "StepTerms",
    "UPDATE_DIAGNOSTICS",
    "accumulate_update",
    "approx_kl",
    "clip_gradients",
    "clip_fraction",
    "clipped_surrogate",
    "gaussian_mean_kl",
    "kl_std",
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
    """Per-rollout GRPO loss ``-min(rho A, clip(rho, 1 - eps, 1 + eps) A)`` (eq. 11, negated), ``(N,)``.

    ``clip_range`` is ``eps > 0``; ``adv_clip_max > 0`` bounds ``|A|`` first (the normalised advantage can
    be large in a group whose rewards barely differ, appendix "Failure Modes"); ``None`` leaves it
    unbounded.
    """
    if ratio.shape != advantages.shape:
        raise ValueError(f"ratio {tuple(ratio.shape)} and advantages {tuple(advantages.shape)} must match")
    A = advantages.to(ratio.dtype)
    if adv_clip_max is not None:
        A = A.clamp(-adv_clip_max, adv_clip_max)
    unclipped = ratio * A  # (N,)
    clipped = ratio.clamp(1.0 - clip_range, 1.0 + clip_range) * A  # (N,)
    return -torch.minimum(unclipped, clipped)  # eq. 11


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


def kl_std(std: torch.Tensor, dt: torch.Tensor, form: str) -> torch.Tensor:
    """The std ``(N,)`` the KL term divides by under ``form`` (module docstring): the transition std
    ``sigma_t sqrt(|dt|)`` itself (``"transition"``) or ``sigma_t = std / sqrt(|dt|)`` (``"flow_grpo"``)."""
    if form == "transition":
        return std
    if form == "flow_grpo":
        return std / dt.abs().sqrt()
    raise ValueError(f"kl_form must be one of {KL_FORMS}, got {form!r}")


def approx_kl(log_prob: torch.Tensor, old_log_prob: torch.Tensor) -> torch.Tensor:
    """``0.5 E[(log pi_theta - log pi_old)^2]``, the second-order estimate of ``KL(old || theta)``, scalar."""
    return 0.5 * ((log_prob - old_log_prob) ** 2).mean()


def clip_fraction(ratio: torch.Tensor, clip_range: float) -> torch.Tensor:
    """Share of ratios outside ``[1 - eps, 1 + eps]`` (where the surrogate's gradient is cut), scalar."""
    return ((ratio - 1.0).abs() > clip_range).to(torch.float32).mean()


def num_trained_steps(num_steps: int, timestep_fraction: float) -> int:
    """How many of the ``num_steps`` sampler steps are trained: ``round(fraction * num_steps)``, at least 1.

    The paper trains the first 60 % of 35 steps, i.e. 21 (Table 5). ``num_steps >= 1`` and
    ``0 < timestep_fraction <= 1``.
    """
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


@dataclass
class StepTerms:
    """Per-rollout terms of one trained step, ``(n,)`` each."""

    loss: torch.Tensor  # -min(rho A, clip(rho) A) + beta KL (with gradient)
    log_prob: torch.Tensor  # log pi_theta(x_{k+1} | x_k), detached
    ratio: torch.Tensor  # rho, detached
    kl_transition: torch.Tensor  # exact KL of the two transitions, detached (0 without a reference)
    kl_flow_grpo: torch.Tensor  # Flow-GRPO's per-step form, |dt| kl_transition, detached
    delta_mu: torch.Tensor  # mean |mu_theta - mu_ref| over the generated elements, detached
    kl_ref: torch.Tensor  # the KL of the form trained on (kl_transition or kl_flow_grpo), detached
    clipped: torch.Tensor  # 1 where |rho - 1| > epsilon (the surrogate's gradient is cut), else 0
    approx_kl: torch.Tensor  # 0.5 (log pi_theta - log pi_old)^2, the per-rollout term of approx_kl


ReferenceMean = Callable[[Trajectory, torch.Tensor, torch.Tensor], torch.Tensor]


class GRPOStepLoss:
    """The GRPO loss of one trained sampler step ``k`` for rollouts ``rows`` (eq. 11 + beta KL).

    ``loss_i = -min(rho_i A_i, clip(rho_i, 1 - epsilon, 1 + epsilon) A_i) + beta KL_i`` with
    ``rho_i = exp(log pi_theta(x_{k+1} | x_k) - log pi_old(x_{k+1} | x_k))`` at the stored states,
    ``KL_i`` of ``kl_form`` (module docstring) between the current and the reference transition.
    ``reference(traj, k, rows)`` returns the reference policy's mean (no gradient); it is needed only
    when ``beta > 0``. The settings are ``UpdateOptions``' ``clip_range``, ``kl_beta``, ``kl_form`` and
    ``AdvantageOptions.clip_max``, checked there.
    """

    def __init__(
        self,
        *,
        epsilon: float,
        beta: float = 0.0,
        kl_form: str = "transition",
        adv_clip_max: float | None = None,
    ):
        self.epsilon, self.beta, self.kl_form, self.adv_clip_max = epsilon, beta, kl_form, adv_clip_max

    def __call__(
        self,
        policy,
        traj: Trajectory,
        k: torch.Tensor,
        rows: torch.Tensor,
        A: torch.Tensor,
        reference: ReferenceMean | None = None,
    ) -> StepTerms:
        n = NUM_CONTEXT_FRAMES
        mu, std = recompute_transition(policy, traj, k, rows)  # (c, C, T', h, w), (c,)
        device = mu.device
        k, rows = k.to(traj.states.device), rows.to(traj.states.device)
        x_next = traj.states[k + 1, rows].to(device)  # (c, C, T', h, w)
        log_prob = transition_log_prob(x_next, mu, std, num_context_frames=n)  # (c,)
        old_log_prob = traj.log_probs[k, rows].to(device)  # (c,)
        rho = likelihood_ratio(log_prob, old_log_prob)  # (c,)
        loss = clipped_surrogate(rho, A.to(device), clip_range=self.epsilon, adv_clip_max=self.adv_clip_max)
        zeros = torch.zeros_like(loss)  # (c,)
        kl_tr, kl_fg, delta_mu = zeros, zeros, zeros
        if self.beta > 0:
            if reference is None:
                raise ValueError("kl_beta > 0 needs the reference policy's mean (reference=...)")
            with torch.no_grad():
                mu_ref = reference(traj, k, rows).to(device)  # (c, C, T', h, w)
            dt = traj.timesteps.to(device)[k + 1] - traj.timesteps.to(device)[k]  # (c,) negative
            kl = gaussian_mean_kl(mu[:, :, n:], mu_ref[:, :, n:], kl_std(std, dt, self.kl_form))  # (c,)
            loss = loss + self.beta * kl
            with torch.no_grad():
                kl_tr = gaussian_mean_kl(mu[:, :, n:], mu_ref[:, :, n:], std)  # (c,)
                kl_fg = kl_tr * dt.abs()  # (c,)
                delta_mu = (mu[:, :, n:] - mu_ref[:, :, n:]).abs().flatten(1).mean(1)  # (c,)
        with torch.no_grad():
            clipped = ((rho - 1.0).abs() > self.epsilon).to(torch.float32)  # (c,)
            approx = 0.5 * (log_prob - old_log_prob) ** 2  # (c,)
        kl_ref = kl_tr if self.kl_form == "transition" else kl_fg
        return StepTerms(
            loss, log_prob.detach(), rho.detach(), kl_tr, kl_fg, delta_mu, kl_ref, clipped, approx
        )


UPDATE_DIAGNOSTICS = (
    "loss",
    "ratio_mean",
    "clip_frac",
    "approx_kl",
    "kl_ref",
    "kl/transition",
    "kl/flow_grpo",
    "delta_mu",
)


def accumulate_update(
    step_loss: GRPOStepLoss,
    policy,
    traj: Trajectory,
    advantages: torch.Tensor,
    trained: torch.Tensor,
    steps: torch.Tensor,
    *,
    backward: Callable[[torch.Tensor], None],
    chunk: int,
    device: torch.device,
    reference: ReferenceMean | None = None,
) -> dict[str, float]:
    """Accumulate the gradient of eq. 11 (+ beta KL) over the trained ``steps (N, S_train)`` of the rollouts
    ``trained (N,)``, ``chunk`` rollouts per forward, and return the update's diagnostics
    (:data:`UPDATE_DIAGNOSTICS`: the summed loss, and the means over trained rollouts and steps of the
    ratio, clip fraction, approximate KL, the KL trained on, both KL forms and ``|mu_theta - mu_ref|``).

    ``backward(loss)`` runs once per (trained step, chunk): memory holds one step's graph, gradients add
    up. The loss is scaled by ``1 / (N S_train)`` (the ``1/G 1/T`` of eq. 11 over every rollout given).
    A policy with ``set_requires_gradient_sync`` (FSDP2) reduces its gradients after the last backward
    only. The diagnostics stay on ``device`` until the end (one host sync).
    """
    N, S_train = steps.shape
    scale = 1.0 / (N * S_train)
    sums = {key: torch.zeros((), device=device) for key in UPDATE_DIAGNOSTICS}
    chunks = [(j, lo) for j in range(S_train) for lo in range(0, N, chunk)]
    sync = getattr(policy, "set_requires_gradient_sync", None)
    for i_chunk, (j, lo) in enumerate(chunks):
        if sync is not None:
            sync(i_chunk == len(chunks) - 1)
        rows = torch.arange(lo, min(N, lo + chunk), device=steps.device)  # (c,)
        k = steps[rows, j]  # (c,)
        terms = step_loss(policy, traj, k, rows, advantages[rows], reference)  # (c,) each
        mask = trained[rows].to(terms.loss.device)  # (c,)
        loss = torch.where(mask, terms.loss, torch.zeros_like(terms.loss)).sum() * scale
        backward(loss)
        with torch.no_grad():
            w = mask.to(torch.float32)  # (c,)
            sums["loss"] += loss.detach().to(device)
            for key, value in (
                ("ratio_mean", terms.ratio),
                ("clip_frac", terms.clipped),
                ("approx_kl", terms.approx_kl),
                ("kl_ref", terms.kl_ref),
                ("kl/transition", terms.kl_transition),
                ("kl/flow_grpo", terms.kl_flow_grpo),
                ("delta_mu", terms.delta_mu),
            ):
                sums[key] += (value * w).sum().to(device)
    denom = max(1, int(trained.sum()) * S_train)
    values = torch.stack([sums[key] for key in UPDATE_DIAGNOSTICS]).tolist()  # the one host sync
    return {key: v if key == "loss" else v / denom for key, v in zip(UPDATE_DIAGNOSTICS, values)}


def clip_gradients(params, max_norm: float | None) -> torch.Tensor:
    """Clip the gradient norm of ``params`` (those with a gradient) to ``max_norm`` (``None``: no clip) and
    return the norm before clipping, a float32 scalar (under FSDP2 the norm over every shard)."""
    params = [p for p in params if p.grad is not None]
    norm = torch.nn.utils.clip_grad_norm_(params, max_norm if max_norm is not None else math.inf)
    if hasattr(norm, "full_tensor"):  # a DTensor under FSDP2
        norm = norm.full_tensor()
    return norm.detach().float()
