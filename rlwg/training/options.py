"""The training stages' options, in the options pattern of ``rlwg.options``: each stage's options come in
groups, each group a frozen dataclass that checks every field it defines in its ``__post_init__``.

``SFTModule(optimizer=..., schedule=...)``, ``EvaluatorModule(optimizer=..., loss=...)`` and
``GRPOModule(sampler=..., update=...)`` take each group as its dataclass or as a dict of its fields (a
checkpoint's hparams hold plain dicts); in a config each group is a mapping under ``model.init_args``
(``--model.init_args.optimizer.lr 3e-4`` on the command line), and jsonargparse builds the dataclass, so
a bad value is refused before any model, logger or loader is built. The groups two stages share live
here: :class:`AdamWOptions` (SFT, the evaluator, and GRPO's ``UpdateOptions`` extends it) and
:class:`LRScheduleOptions` (SFT and the evaluator).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from rlwg.options import Options, check_choice, check_number

__all__ = ["AdamWOptions", "LR_SCHEDULES", "LRScheduleOptions", "check_renamed_hparams"]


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
