"""The options of GRPO post-training, grouped as the algorithm reads them: the sampler that draws the
rollouts, the group advantage that scores them, and the update that trains on them.

``GRPOModule(sampler=..., advantage=..., update=...)`` takes each group as its dataclass or as a dict of
its fields; in a config each group is a mapping under ``model.init_args``
(``--model.init_args.sampler.num_steps 10`` on the command line). Each group checks its own fields when it
is built (``rlwg.options``), :class:`GRPOOptions` what ties two groups together, and
:func:`check_module_options` the module's own arguments: every option once, before any model, logger or
loader is built.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from rlwg.diffusion import DEFAULT_ETA, DEFAULT_NOISE_FORM, DEFAULT_SHIFT, NOISE_FORMS, PAPER_NUM_STEPS
from rlwg.options import Options, check_choice, check_number, raise_bad_options
from rlwg.rewards.advantage import ADVANTAGE_BASELINES, ADVANTAGE_SOURCES
from rlwg.training.grpo_loss import KL_FORMS, num_trained_steps
from rlwg.training.options import AdamWOptions

__all__ = [
    "ADVANTAGE_SOURCES",
    "AdvantageOptions",
    "GRPOOptions",
    "SamplerOptions",
    "UpdateOptions",
    "check_module_options",
]

TIMESTEP_SELECTIONS = ("first", "random")


@dataclass(frozen=True)
class SamplerOptions(Options):
    """How the rollouts are drawn (``rlwg.diffusion.rollout``, paper 3.3).

    Args:
        num_steps: steps of the SDE sampler from noise (``t = 1``) to the video (``t = 0``); Table 5: 35.
        eta: the sampler's stochasticity, ``sigma_t = eta sqrt(t / (1 - t))`` (``noise_form``
            ``"flow_grpo"``); 1 is Flow-GRPO's. GRPO needs ``eta > 0``: at 0 (the ODE) the rollouts of a
            group would not differ.
        shift: timestep shift of the schedule, ``t' = shift t / (1 + (shift - 1) t)``; above 1 it spends
            more of the steps at high noise.
        noise_form: ``"flow_grpo"`` (above) or ``"constant"`` (``sigma_t = eta``, DanceGRPO's form).
        cfg_scale: classifier-free guidance over the actions (Table 5: 0, none).
        same_noise: the rollouts of a group start from the same initial noise (the paper) and differ
            only by the SDE's per-step noise.
        seed: base seed of the rollout noise; iteration ``k`` draws each context's noise from
            ``(seed, k, context index)``, so a resumed run repeats an uninterrupted one without saving
            generator states.
        noise_period: ``None``: fresh rollout noise every iteration. ``P``: iteration ``k`` draws the
            noise of iteration ``k mod P``, so with the same contexts iterations ``P, P+1, ..`` replay
            the contexts and noise of ``0, 1, ..``: their summed reward differs from the first ones' only
            through what training changed (a paired first-versus-last comparison).
        batch_size: contexts sampled together in one sampler call (one forward of ``batch_size * G``
            rollouts per step); ``None``: every context of the batch at once. Each context's noise is its
            own, so the rollouts do not depend on it beyond floating-point summation order.
        sde_steps: ``None``: every step is an SDE step. ``k``: only the first ``k`` steps draw noise, the
            rest are ODE steps (MixGRPO-style), so the spread within a group comes from the trained steps
            alone; the trained steps (``update.timestep_selection`` ``"first"``) must lie among them.
    """

    num_steps: int = PAPER_NUM_STEPS
    eta: float = DEFAULT_ETA
    shift: float = DEFAULT_SHIFT
    noise_form: str = DEFAULT_NOISE_FORM
    cfg_scale: float = 0.0
    same_noise: bool = True
    seed: int = 0
    noise_period: int | None = None
    batch_size: int | None = None
    sde_steps: int | None = None

    def problems(self) -> dict[str, str | None]:
        n = check_number
        steps = n(self.num_steps, low=1, integer=True)
        return {
            **super().problems(),
            "num_steps": steps,
            "eta": n(self.eta, low=0, high=1, low_open=True)
            and f"must lie in (0, 1], got {self.eta!r}: GRPO needs a stochastic sampler (eta = 0 is the ODE)",
            "shift": n(self.shift, low=0, low_open=True),
            "noise_form": check_choice(self.noise_form, NOISE_FORMS),
            "cfg_scale": n(self.cfg_scale, low=0),
            "seed": n(self.seed, low=0, integer=True),
            "noise_period": n(self.noise_period, low=1, integer=True, allow_none=True),
            "batch_size": n(self.batch_size, low=1, integer=True, allow_none=True),
            "sde_steps": None
            if steps
            else n(self.sde_steps, low=1, high=self.num_steps, integer=True, allow_none=True),
        }


@dataclass(frozen=True)
class AdvantageOptions(Options):
    """How a group's rewards become advantages (eq. 10, ``rlwg.rewards.group_advantages``).

    Args:
        source: ``"group"`` (GRPO): the group advantages of eq. 10. ``"random"``: the null control of a
            grounding experiment: each group's trained rollouts get z-scored standard normals (seeded by
            ``(seed, iteration, rank)``) instead, so the update has GRPO's size and statistics but no
            information from the rewards (which are still computed and logged). ``"negated"``: minus the
            group advantages (a sign test: the update must then lower the rewards it raises under
            ``"group"``).
        unreadable_weight: weight of readability as a reward term. 0 (docs/conventions.md): invalid rollouts
            get no advantage and no gradient, so nothing pushes the policy away from videos the evaluator
            cannot read; > 0: in a group that mixes readable and unreadable rollouts the unreadable ones
            get a negative advantage and are trained on too.
        clip_max: the bound on ``|A|`` (``None``: unbounded).
        baseline: what a rollout's score is measured against: ``"group"``, eq. 10's per-reward z-scores
            within its group; ``"leave_one_out"``, each reward standardised over the batch's readable
            rollouts and the rollout's summed score minus the mean of the others of its group (no
            per-group std), an unreadable rollout scoring the batch's lowest readable score
            (``rlwg.rewards.leave_one_out_advantages``; then ``unreadable_weight`` must be 0).
    """

    source: str = "group"
    unreadable_weight: float = 0.0
    clip_max: float | None = 5.0
    baseline: str = "group"

    def problems(self) -> dict[str, str | None]:
        loo_weight = self.baseline == "leave_one_out" and self.unreadable_weight != 0
        return {
            **super().problems(),
            "baseline": check_choice(self.baseline, ADVANTAGE_BASELINES),
            "unreadable_weight": (
                "must be 0 with baseline 'leave_one_out' (it scores unreadable rollouts at the batch's floor)"
                if loo_weight
                else check_number(self.unreadable_weight, low=0)
            ),
            "source": check_choice(self.source, ADVANTAGE_SOURCES),
            "clip_max": check_number(self.clip_max, low=0, low_open=True, allow_none=True),
        }


@dataclass(frozen=True)
class UpdateOptions(AdamWOptions):
    """How the policy is trained on the rollouts (eq. 11 plus the KL): AdamW's options
    (:class:`rlwg.training.options.AdamWOptions`: ``lr``, ``weight_decay``, ``betas``, ``eps``, the paper's
    Table 5 by default; ``lr`` 0 draws rollouts and rewards without moving the policy, a probe) and these.

    Args:
        timestep_fraction: the share of the sampler's steps that is trained, ``round(fraction * num_steps)``
            of them (the paper: 21 of 35).
        timestep_selection: which steps are trained: the first ones (``"first"``, the paper) or a random
            subset of that size per rollout (``"random"``).
        inner_epochs: optimizer steps per batch of rollouts, all against the stored old log-probs.
        clip_range: ``epsilon`` of eq. 11. The log-probs are per-element means, so per-step ratios stay
            within ~1e-3 of 1 and the clip range is small (Flow-GRPO's 1e-4); with one inner epoch the
            ratio is exactly 1 and clipping is inert.
        kl_beta: weight of the KL to the reference policy (0: no reference is kept).
        kl_form: what the KL term is (``rlwg.training.grpo_loss``): ``"transition"``, the exact KL of the
            two Gaussian transitions (``||mu - mu_ref||^2 / (2 sigma_t^2 |dt|)``), or ``"flow_grpo"``,
            Flow-GRPO's per-step form (``/ (2 sigma_t^2)``, i.e. ``|dt|`` times the exact KL). A
            ``kl_beta`` copied from Flow-GRPO means the same anchoring only under ``"flow_grpo"``; both
            forms are logged (``kl/transition``, ``kl/flow_grpo``) either way.
        max_grad_norm: gradient-norm clip (``None``: off).
        micro_batch_size: rollouts per forward in the update (``None``: those of one sampler call, so the
            recomputed log-probs of the first update equal the stored ones bit for bit).
        trained_parameters: a regular expression; only the world model's parameters whose names it
            matches from the start (``re.match``) are trained, the rest stay frozen (``None``: all of
            them). :data:`ACTION_ADALN` is ``ActionDiT``'s action pathway and adaLN modulation,
            :data:`ACTION_PATHWAY` the action pathway alone.
    """

    timestep_fraction: float = 0.6
    timestep_selection: str = "first"
    inner_epochs: int = 1
    clip_range: float = 1e-4
    kl_beta: float = 0.04
    kl_form: str = "transition"
    max_grad_norm: float | None = 1.0
    micro_batch_size: int | None = None
    trained_parameters: str | None = None

    def problems(self) -> dict[str, str | None]:
        n = check_number
        return {
            "trained_parameters": _pattern_problem(self.trained_parameters),
            **super().problems(),
            "timestep_fraction": n(self.timestep_fraction, low=0, high=1, low_open=True),
            "timestep_selection": check_choice(self.timestep_selection, TIMESTEP_SELECTIONS),
            "inner_epochs": n(self.inner_epochs, low=1, integer=True),
            "clip_range": n(self.clip_range, low=0, low_open=True),
            "kl_beta": n(self.kl_beta, low=0),
            "kl_form": check_choice(self.kl_form, KL_FORMS),
            "max_grad_norm": n(self.max_grad_norm, low=0, low_open=True, allow_none=True),
            "micro_batch_size": n(self.micro_batch_size, low=1, integer=True, allow_none=True),
        }


ACTION_ADALN = r"(action_embedder|ray_embed|blocks\.\d+\.adaLN_modulation)\."
"""``update.trained_parameters`` for ``ActionDiT``: the action embedder, the camera-ray projection and each
block's adaLN modulation (about a fifth of its parameters), the pathway that carries the command into the
network (``benchmarks/results/grpo_snr.md`` measures its per-rollout signal against training every
parameter)."""

ACTION_PATHWAY = r"(action_embedder|ray_embed)\."
"""``update.trained_parameters`` for ``ActionDiT``: the action embedder and the camera-ray projection only,
where the commanded motion enters (446,016 of the shipped model's 4,994,496 parameters;
``benchmarks/results/grpo_snr.md`` measures its per-rollout signal against training every parameter)."""


def _pattern_problem(pattern: str | None) -> str | None:
    if pattern is None:
        return None
    if not isinstance(pattern, str) or not pattern:
        return f"must be a regular expression over parameter names or null, got {pattern!r}"
    try:
        re.compile(pattern)
    except re.error as err:
        return f"is not a regular expression ({err}): {pattern!r}"
    return None


@dataclass(frozen=True)
class GRPOOptions(Options):
    """The three groups together, as ``GRPOModule.options`` holds them; checks what ties two groups
    together (each group checked its own fields)."""

    sampler: SamplerOptions
    advantage: AdvantageOptions
    update: UpdateOptions

    def problems(self) -> dict[str, str | None]:
        return {**super().problems(), "sampler.sde_steps": _sde_steps_problem(self.sampler, self.update)}


def _sde_steps_problem(s: SamplerOptions, u: UpdateOptions) -> str | None:
    """With ``sampler.sde_steps`` set, every trained step must be one of the SDE steps."""
    if s.sde_steps is None:
        return None
    if u.timestep_selection != "first":
        return (
            f"is {s.sde_steps}, but update.timestep_selection {u.timestep_selection!r} may train ODE steps "
            "(no density): use timestep_selection 'first' or sde_steps null"
        )
    trained = num_trained_steps(s.num_steps, u.timestep_fraction)
    if trained > s.sde_steps:
        return (
            f"is {s.sde_steps}, fewer than the {trained} trained steps (update.timestep_fraction "
            f"{u.timestep_fraction} of {s.num_steps}): raise sde_steps or lower timestep_fraction"
        )
    return None


def check_module_options(options: GRPOOptions, args: dict[str, Any]) -> None:
    """The arguments of ``GRPOModule`` outside the groups (``args``), and how they combine with the groups'
    options, checked at construction: one ``ValueError`` listing each bad option on its own line."""
    n = check_number
    problems = {
        "group_size": n(args["group_size"], low=2, integer=True),
        "val_group_size": n(args["val_group_size"], low=1, integer=True),
        "start_iteration": n(args["start_iteration"], low=0, integer=True),
        "reference_device": check_choice(args["reference_device"], ("same", "cpu")),
    }
    raise_bad_options("GRPOModule", problems)
    if args["lora"] is not None and args["reference_device"] != "same":
        raise ValueError(
            "reference_device='cpu' moves the frozen reference copy; with lora the reference is the policy "
            "with its adapters off (no copy), so leave reference_device at 'same'"
        )
    if args["lora"] is not None and options.update.trained_parameters is not None:
        raise ValueError(
            "update.trained_parameters with lora: LoRA trains its adapters only; set one of the two"
        )
    if args["reference_model"] is not None:
        if options.update.kl_beta == 0:
            raise ValueError(
                "reference_model is only the KL anchor, and update.kl_beta=0 keeps no reference: "
                "drop reference_model or set update.kl_beta > 0"
            )
        if args["lora"] is not None:
            raise ValueError(
                "reference_model with lora is not supported: with LoRA the reference is the policy with "
                "its adapters off; continue a LoRA run from its Lightning checkpoint, or train fully"
            )
