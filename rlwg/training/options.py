"""The options pattern of the training stages: each stage's options come in groups, each group a frozen
dataclass that checks every field it defines in its ``__post_init__``.

``SFTModule(optimizer=..., schedule=...)``, ``EvaluatorModule(optimizer=..., loss=...)`` and
``GRPOModule(sampler=..., update=...)`` take each group as its dataclass or as a dict of its fields (a
checkpoint's hparams hold plain dicts); in a config each group is a mapping under ``model.init_args``
(``--model.init_args.optimizer.lr 3e-4`` on the command line), and jsonargparse builds the dataclass, so
a bad value is refused before any model, logger or loader is built. The groups two stages share live
here: :class:`AdamWOptions` (SFT, the evaluator, and GRPO's ``UpdateOptions`` extends it) and
:class:`LRScheduleOptions` (SFT and the evaluator).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, TypeVar

__all__ = [
    "AdamWOptions",
    "LR_SCHEDULES",
    "LRScheduleOptions",
    "Options",
    "OptionsError",
    "check_choice",
    "check_number",
    "check_renamed_hparams",
    "raise_bad_options",
]

O = TypeVar("O", bound="Options")


def check_number(
    value,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    integer: bool = False,
    allow_none: bool = False,
) -> str | None:
    """What is wrong with a numeric option, as the rest of a sentence ("must be ..., got ..."), or ``None``.

    ``low`` / ``high`` bound it (``*_open``: strictly); NaN, inf and booleans are always wrong.
    """
    if value is None:
        return None if allow_none else "must be set, got None"
    bounds = []
    if low is not None:
        bounds.append(f"{'>' if low_open else '>='} {low:g}")
    if high is not None:
        bounds.append(f"{'<' if high_open else '<='} {high:g}")
    kind = "an integer" if integer else "a finite number"
    want = f"{kind} {' and '.join(bounds)}".rstrip()
    wrong = isinstance(value, bool) or not isinstance(value, int if integer else (int, float))
    wrong = wrong or not math.isfinite(value)
    wrong = wrong or (low is not None and (value < low or (low_open and value == low)))
    wrong = wrong or (high is not None and (value > high or (high_open and value == high)))
    return f"must be {want}, got {value!r}" if wrong else None


def check_choice(value, choices) -> str | None:
    """``None`` when ``value`` is one of ``choices``, else what is wrong with it."""
    return None if value in tuple(choices) else f"must be one of {tuple(choices)}, got {value!r}"


class OptionsError(ValueError):
    """Bad options of ``owner`` (a module or an option group): ``problems`` maps each bad option's name to
    what is wrong with it; the message lists them, one line each."""

    def __init__(self, owner: str, problems: dict[str, str]) -> None:
        self.owner, self.problems = owner, dict(problems)
        bad = [f"{name} {why}" for name, why in self.problems.items()]
        text = bad[0] if len(bad) == 1 else f"{len(bad)} bad options:\n" + "\n".join(f"  {b}" for b in bad)
        super().__init__(f"{owner}: {text}")


def raise_bad_options(owner: str, problems: dict[str, str | None]) -> None:
    """Raise one :class:`OptionsError` listing every bad option of ``owner``; nothing if all are fine.

    ``problems`` maps an option's name to what is wrong with it (``None``: nothing), as
    :func:`check_number` and :func:`check_choice` return.
    """
    bad = {name: why for name, why in problems.items() if why}
    if bad:
        raise OptionsError(owner, bad)


@dataclass(frozen=True)
class Options:
    """What every option group shares. A subclass is a frozen dataclass whose :meth:`problems` says what
    is wrong with each field it defines (a subclass of a group adds its own fields' to its parent's);
    construction raises one :class:`OptionsError` naming every bad field. (A dataclass itself, so that
    jsonargparse reads its subclasses as plain nested options, not as classes to pick.)"""

    def __post_init__(self) -> None:
        raise_bad_options(type(self).__name__, self.problems())

    def problems(self) -> dict[str, str | None]:
        """What is wrong with each field (``None`` where nothing is)."""
        return {}

    @classmethod
    def coerce(cls: type[O], value: Any, owner: str, name: str, default: O | None = None) -> O:
        """``value`` as an instance: an instance is kept, a mapping of fields replaces those of ``default``
        (the module's default for the argument; the class's defaults when ``None``), as a config's mapping
        does, and ``None`` gives ``default``. ``owner`` and ``name`` (the module and its argument) name a
        wrong value."""
        base = cls() if default is None else default
        if value is None:
            return base
        if isinstance(value, cls):
            return value
        if isinstance(value, Mapping):
            known = {f.name for f in fields(cls)}
            unknown = sorted(set(value) - known)
            if unknown:
                raise ValueError(
                    f"{owner}: {name} has no option(s) {', '.join(map(repr, unknown))}; "
                    f"its options are {', '.join(sorted(known))}"
                )
            try:
                return replace(base, **value)
            except OptionsError as err:  # named as the module's argument: "sampler.num_steps"
                raise OptionsError(owner, {f"{name}.{k}": v for k, v in err.problems.items()}) from None
        raise TypeError(
            f"{owner}: {name} must be a {cls.__name__} or a dict of its fields, got {type(value).__name__}"
        )

    def as_dict(self) -> dict[str, Any]:
        """The fields as plain values (hparams.yaml and checkpoints hold plain values; tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def _betas_problem(betas) -> str | None:
    ok = isinstance(betas, (tuple, list)) and len(betas) == 2
    if ok and all(check_number(b, low=0, high=1, high_open=True) is None for b in betas):
        return None
    return f"must be two numbers in [0, 1), got {betas!r}"


@dataclass(frozen=True)
class AdamWOptions(Options):
    """AdamW (paper appendix, hyperparameter table: the same for SFT and GRPO; constant learning rate).

    Args:
        lr: the learning rate; 0 leaves the weights where they are (a probe of everything else).
        weight_decay: decoupled weight decay, on matrices only (``rlwg.training.common.build_adamw``).
        betas: the moment coefficients ``(beta1, beta2)``.
        eps: the denominator's epsilon.
    """

    lr: float = 1e-4
    weight_decay: float = 0.1
    betas: tuple[float, float] = (0.9, 0.99)
    eps: float = 1e-8

    def __post_init__(self) -> None:
        if isinstance(self.betas, list):  # a checkpoint's or a YAML file's list
            object.__setattr__(self, "betas", tuple(self.betas))
        super().__post_init__()

    def problems(self) -> dict[str, str | None]:
        return {
            **super().problems(),
            "lr": check_number(self.lr, low=0),
            "weight_decay": check_number(self.weight_decay, low=0),
            "betas": _betas_problem(self.betas),
            "eps": check_number(self.eps, low=0, low_open=True),
        }


LR_SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class LRScheduleOptions(Options):
    """The learning-rate factor over training (``rlwg.training.common.LRSchedule``).

    Args:
        kind: after the warm-up, ``"constant"`` (the paper) or ``"cosine"``: at optimizer step ``k``
            ``warm(k) * (r + (1 - r) (1 + cos(pi min(1, p))) / 2)`` with ``r = min_lr_ratio``, so the
            learning rate falls from ``lr`` to ``r * lr`` and stays there. The progress ``p`` is the wall
            clock since the first training step (rank 0's under DDP) over ``seconds`` when given (runs
            bounded by ``--trainer.max_time``), else ``k / steps``, else ``k`` over the trainer's
            ``estimated_stepping_batches`` (an error when that is infinite).
        warmup_steps: linear warm-up ``warm(k) = min(1, (k + 1) / warmup_steps)`` (0: none).
        seconds, steps: the cosine's horizon (``kind="cosine"`` only).
        min_lr_ratio: the cosine's floor, a fraction of ``lr``.
    """

    kind: str = "constant"
    warmup_steps: int = 0
    seconds: float | None = None
    steps: int | None = None
    min_lr_ratio: float = 0.02

    def problems(self) -> dict[str, str | None]:
        problems = {
            **super().problems(),
            "kind": check_choice(self.kind, LR_SCHEDULES),
            "warmup_steps": check_number(self.warmup_steps, low=0, integer=True),
            "seconds": check_number(self.seconds, low=0, low_open=True, allow_none=True),
            "steps": check_number(self.steps, low=1, integer=True, allow_none=True),
            "min_lr_ratio": check_number(self.min_lr_ratio, low=0, high=1),
        }
        horizon = self.seconds is not None or self.steps is not None
        if not any(problems.values()) and self.kind == "constant" and horizon:
            problems["kind"] = "is 'constant', but seconds / steps set the horizon of kind='cosine'"
        return problems


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return list(a) == list(b)
    return a == b


def check_renamed_hparams(owner: str, stored: Mapping[str, Any], renamed: Mapping[str, str], hparams) -> None:
    """Refuse a checkpoint whose hparams (``stored``) hold options under the flat names they had before they
    were grouped (``renamed``: old name -> ``"group.field"``) with values that differ from this module's
    ``hparams``: a module rebuilt from such a checkpoint would silently run with other options. Equal values
    (or no old names) pass."""
    differ = {}
    for old, value in stored.items():
        group, _, field = renamed.get(old, "").partition(".")
        if field and isinstance(hparams.get(group), Mapping) and not _same(hparams[group].get(field), value):
            differ[old] = (renamed[old], value)
    if not differ:
        return
    groups: dict[str, dict[str, Any]] = {}
    for new, value in differ.values():
        group, _, field = new.partition(".")
        groups.setdefault(group, {})[field] = value
    given = ", ".join(f"{group}={fields_!r}" for group, fields_ in groups.items())
    raise ValueError(
        f"{owner}: the checkpoint was written before its options were grouped, and its "
        + ", ".join(f"{old} (now {new})" for old, (new, _) in differ.items())
        + f" differ from this module's; pass them grouped, e.g. {owner}.load_from_checkpoint(path, {given}), "
        "or under model.init_args of the config you resume with"
    )
