"""The options of GRPO post-training, grouped as the algorithm reads them: the sampler that draws the
rollouts, the group advantage that scores them, and the update that trains on them.

``GRPOModule(sampler=..., advantage=..., update=...)`` takes each group as its dataclass or as a dict of
its fields; in a config each group is a mapping under ``model.init_args``
(``--model.init_args.sampler.num_steps 10`` on the command line).
Every option is checked at construction, before any model, logger or loader is built.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from rlwg.diffusion import NOISE_FORMS
from rlwg.rewards.advantage import ADVANTAGE_SOURCES
from rlwg.training.common import check_choice, check_number, raise_bad_options
from rlwg.training.grpo_loss import KL_FORMS, num_trained_steps

__all__ = [
    "ADVANTAGE_SOURCES",
    "AdvantageOptions",
    "GRPOOptions",
    "SamplerOptions",
    "UpdateOptions",
    "as_options",
    "check_module_options",
    "option_problems",
    "options_dict",
]

TIMESTEP_SELECTIONS = ("first", "random")


@dataclass(frozen=True)
class SamplerOptions:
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

    num_steps: int = 35
    eta: float = 1.0
    shift: float = 3.0
    noise_form: str = "flow_grpo"
    cfg_scale: float = 0.0
    same_noise: bool = True
    seed: int = 0
    noise_period: int | None = None
    batch_size: int | None = None
    sde_steps: int | None = None


@dataclass(frozen=True)
class AdvantageOptions:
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
    """

    source: str = "group"
    unreadable_weight: float = 0.0
    clip_max: float | None = 5.0


@dataclass(frozen=True)
class UpdateOptions:
    """How the policy is trained on the rollouts (eq. 11 plus the KL, AdamW).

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
        lr: AdamW's learning rate (Table 5), constant; 0 draws rollouts and rewards without moving the
            policy (a probe).
        weight_decay: AdamW's decoupled weight decay (Table 5).
        betas: AdamW's moment coefficients (Table 5).
        eps: AdamW's epsilon.
        max_grad_norm: gradient-norm clip (``None``: off).
        micro_batch_size: rollouts per forward in the update (``None``: those of one sampler call, so the
            recomputed log-probs of the first update equal the stored ones bit for bit).
    """

    timestep_fraction: float = 0.6
    timestep_selection: str = "first"
    inner_epochs: int = 1
    clip_range: float = 1e-4
    kl_beta: float = 0.04
    kl_form: str = "transition"
    lr: float = 1e-4
    weight_decay: float = 0.1
    betas: tuple[float, float] = (0.9, 0.99)
    eps: float = 1e-8
    max_grad_norm: float | None = 1.0
    micro_batch_size: int | None = None


@dataclass(frozen=True)
class GRPOOptions:
    """The three groups together, as ``GRPOModule.options`` holds them."""

    sampler: SamplerOptions
    advantage: AdvantageOptions
    update: UpdateOptions


def as_options(cls: type, value: Any, name: str):
    """``value`` as an instance of the options dataclass ``cls``: an instance is kept, a mapping of its
    fields is converted (a checkpoint's hparams hold plain dicts), ``None`` gives the defaults."""
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if isinstance(value, Mapping):
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(value) - known)
        if unknown:
            raise ValueError(
                f"GRPOModule: {name} has no option(s) {', '.join(map(repr, unknown))}; "
                f"its options are {', '.join(sorted(known))}"
            )
        value = dict(value)
        if "betas" in value and isinstance(value["betas"], list):
            value["betas"] = tuple(value["betas"])
        return cls(**value)
    raise TypeError(
        f"GRPOModule: {name} must be a {cls.__name__} or a dict of its fields, got {type(value).__name__}"
    )


def option_problems(
    sampler: SamplerOptions, advantage: AdvantageOptions, update: UpdateOptions
) -> dict[str, str | None]:
    """What is wrong with each grouped option (``"sampler.num_steps"`` ...), ``None`` where nothing is."""
    n = check_number
    s, a, u = sampler, advantage, update
    betas = u.betas
    betas_ok = isinstance(betas, (tuple, list)) and len(betas) == 2
    problems = {
        "sampler.num_steps": n(s.num_steps, low=1, integer=True),
        "sampler.shift": n(s.shift, low=0, low_open=True),
        "sampler.cfg_scale": n(s.cfg_scale, low=0),
        "sampler.noise_form": check_choice(s.noise_form, NOISE_FORMS),
        "sampler.seed": n(s.seed, low=0, integer=True),
        "sampler.noise_period": n(s.noise_period, low=1, integer=True, allow_none=True),
        "sampler.batch_size": n(s.batch_size, low=1, integer=True, allow_none=True),
        "sampler.eta": n(s.eta, low=0, high=1, low_open=True)
        and f"must lie in (0, 1], got {s.eta!r}: GRPO needs a stochastic sampler (eta = 0 is the ODE)",
        "advantage.source": check_choice(a.source, ADVANTAGE_SOURCES),
        "advantage.unreadable_weight": n(a.unreadable_weight, low=0),
        "advantage.clip_max": n(a.clip_max, low=0, low_open=True, allow_none=True),
        "update.timestep_fraction": n(u.timestep_fraction, low=0, high=1, low_open=True),
        "update.timestep_selection": check_choice(u.timestep_selection, TIMESTEP_SELECTIONS),
        "update.inner_epochs": n(u.inner_epochs, low=1, integer=True),
        "update.clip_range": n(u.clip_range, low=0, low_open=True),
        "update.kl_beta": n(u.kl_beta, low=0),
        "update.kl_form": check_choice(u.kl_form, KL_FORMS),
        "update.lr": n(u.lr, low=0),
        "update.weight_decay": n(u.weight_decay, low=0),
        "update.betas": None
        if betas_ok and all(n(b, low=0, high=1, high_open=True) is None for b in betas)
        else f"must be two numbers in [0, 1), got {betas!r}",
        "update.eps": n(u.eps, low=0, low_open=True),
        "update.max_grad_norm": n(u.max_grad_norm, low=0, low_open=True, allow_none=True),
        "update.micro_batch_size": n(u.micro_batch_size, low=1, integer=True, allow_none=True),
    }
    problems["sampler.sde_steps"] = (
        _sde_steps_problem(s, u) if problems["sampler.num_steps"] is None else None
    )
    return problems


def _sde_steps_problem(s: SamplerOptions, u: UpdateOptions) -> str | None:
    """``sampler.sde_steps`` must be a step count whose SDE steps hold every trained step."""
    bad = check_number(s.sde_steps, low=1, high=s.num_steps, integer=True, allow_none=True)
    if bad is not None or s.sde_steps is None:
        return bad
    if u.timestep_selection != "first":
        return (
            f"is {s.sde_steps}, but update.timestep_selection {u.timestep_selection!r} may train ODE steps "
            "(no density): use timestep_selection 'first' or sde_steps null"
        )
    try:
        trained = num_trained_steps(s.num_steps, u.timestep_fraction)
    except ValueError:
        return None  # update.timestep_fraction reports its own problem
    if trained > s.sde_steps:
        return (
            f"is {s.sde_steps}, fewer than the {trained} trained steps (update.timestep_fraction "
            f"{u.timestep_fraction} of {s.num_steps}): raise sde_steps or lower timestep_fraction"
        )
    return None


def options_dict(options) -> dict[str, Any]:
    """An options dataclass as a plain dict (hparams.yaml and checkpoints hold plain values)."""
    out = asdict(options)
    if "betas" in out:
        out["betas"] = list(out["betas"])
    return out


def check_module_options(options: GRPOOptions, args: dict[str, Any]) -> None:
    """Every option of ``GRPOModule`` (``args``: its arguments) checked at construction, before any model,
    logger or loader is built: one ``ValueError`` listing each bad option on its own line."""
    n = check_number
    problems = {
        "group_size": n(args["group_size"], low=2, integer=True),
        "val_group_size": n(args["val_group_size"], low=1, integer=True),
        "start_iteration": n(args["start_iteration"], low=0, integer=True),
        "reference_device": check_choice(args["reference_device"], ("same", "cpu")),
        **option_problems(options.sampler, options.advantage, options.update),
    }
    raise_bad_options("GRPOModule", problems)
    if args["lora"] is not None and args["reference_device"] != "same":
        raise ValueError(
            "reference_device='cpu' moves the frozen reference copy; with lora the reference is the policy "
            "with its adapters off (no copy), so leave reference_device at 'same'"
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
