"""Helpers shared by the training stages: the paper's AdamW, EMA weights, a warm-up + cosine lr factor,
loading a world model."""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable

import torch
from torch import nn

# Paper appendix, hyperparameter table (SFT and GRPO): fused AdamW, constant learning rate.
ADAMW_DEFAULTS = {"lr": 1e-4, "weight_decay": 0.1, "betas": (0.9, 0.99), "eps": 1e-8}


def warmup_cosine(step: int, warmup_steps: int, progress: float, floor: float) -> float:
    """The learning-rate factor of a linear warm-up then a cosine to ``floor``: at optimizer step ``step``
    ``min(1, (step + 1) / warmup_steps) * (floor + (1 - floor) (1 + cos(pi min(1, progress))) / 2)``
    (no warm-up when ``warmup_steps <= 0``); ``progress`` is the fraction of the horizon gone (steps or
    wall clock, the caller's choice), past 1 the factor stays at ``floor``."""
    warm = min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0
    cosine = 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    return warm * (floor + (1.0 - floor) * cosine)


def build_adamw(
    modules: Iterable[nn.Module],
    *,
    lr: float = ADAMW_DEFAULTS["lr"],
    weight_decay: float = ADAMW_DEFAULTS["weight_decay"],
    betas: tuple[float, float] = ADAMW_DEFAULTS["betas"],
    eps: float = ADAMW_DEFAULTS["eps"],
) -> torch.optim.AdamW:
    """AdamW over the trainable parameters of ``modules``; fused when they all live on CUDA.

    Weight decay applies to matrices only: decaying biases and the learned null-action embedding
    would pull them toward 0 for no regularising benefit.
    """
    params = [p for m in modules for p in m.parameters() if p.requires_grad]
    if not params:
        raise ValueError("build_adamw: no trainable parameters in the given modules")
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    fused = all(p.is_cuda for p in params)
    return torch.optim.AdamW(groups, lr=lr, betas=betas, eps=eps, fused=fused)


def freeze(module):
    """Eval mode and no gradients, in place, for an ``nn.Module`` (a frozen evaluator, a reference
    policy); any other object (an evaluator that is no module) passes unchanged."""
    if isinstance(module, nn.Module):
        module.requires_grad_(False)
        module.eval()
    return module


def frozen_copy(model: nn.Module) -> nn.Module:
    """A deep copy with gradients off, in eval mode (a reference policy, an EMA shadow)."""
    return freeze(copy.deepcopy(model))


class EMA(nn.Module):
    """Exponential moving average ``theta_ema <- decay theta_ema + (1 - decay) theta`` of a model.

    A submodule, so its weights travel in the LightningModule's checkpoint. Not
    ``torch.optim.swa_utils.AveragedModel``: that one adds an ``n_averaged`` entry to the state dict
    (so SFT checkpoints written before would no longer load strictly) and counts its own updates,
    while this warm-up follows the optimizer step that a resumed run restores.
    """

    def __init__(self, model: nn.Module, decay: float = 0.999):
        super().__init__()
        if not 0.0 < decay < 1.0:
            raise ValueError(f"EMA decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.module = frozen_copy(model)

    @torch.no_grad()
    def update(self, model: nn.Module, step: int | None = None) -> None:
        """One EMA step; with ``step``, the decay warms up as ``min(decay, (1 + step) / (10 + step))`` so
        that a short run is not dominated by the initial weights."""
        decay = self.decay if step is None else min(self.decay, (1 + step) / (10 + step))
        ema = list(self.module.parameters())
        src = [p.detach().to(e.dtype) for p, e in zip(model.parameters(), ema)]
        torch._foreach_lerp_(ema, src, 1.0 - decay)
        for b_ema, b in zip(self.module.buffers(), model.buffers()):
            b_ema.copy_(b)

    def train(self, mode: bool = True) -> EMA:
        # The shadow never trains (no dropout or batch statistics of its own).
        super().train(mode)
        self.module.eval()
        return self


def world_model_config(model: nn.Module) -> dict | None:
    """The ``world_model_config`` entry a checkpoint records so that ``load_world_model`` can rebuild the
    exact architecture (constructor options such as ``parametrisation`` included); ``None`` for a model
    without a ``config`` dict."""
    config = getattr(model, "config", None)
    if not isinstance(config, dict):
        return None
    return {"architecture": type(model).__name__, "model_kwargs": config}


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


def raise_bad_options(owner: str, problems: dict[str, str | None]) -> None:
    """Raise one ``ValueError`` listing every bad option of ``owner``, one line each; nothing if all are fine.

    ``problems`` maps an option's name to what is wrong with it (``None``: nothing), as
    :func:`check_number` and :func:`check_choice` return.
    """
    bad = [f"{name} {why}" for name, why in problems.items() if why]
    if len(bad) == 1:
        raise ValueError(f"{owner}: {bad[0]}")
    if bad:
        raise ValueError(f"{owner}: {len(bad)} bad options:\n" + "\n".join(f"  {line}" for line in bad))
