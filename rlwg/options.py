"""The options pattern of rlwg: a component's options come in groups, each a frozen dataclass that checks
every field it defines when it is built (:class:`Options`), and a bad value is one :class:`OptionsError`
that names every bad field, one line each.

The training stages' groups (``rlwg.training.options``, ``rlwg.training.grpo_options``, the SFT and
evaluator modules) and the synthetic world's ``RenderOptions`` are such groups; :func:`check_number` and
:func:`check_choice` say what is wrong with one value.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, TypeVar

__all__ = ["Options", "OptionsError", "check_choice", "check_number", "raise_bad_options"]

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
