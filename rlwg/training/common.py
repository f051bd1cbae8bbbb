"""Helpers shared by the training stages: the paper's AdamW, EMA weights, the learning-rate schedule
(warm-up, then constant or a cosine over steps or wall-clock seconds), frozen copies. Their options are
``rlwg.training.options.AdamWOptions`` and ``LRScheduleOptions``."""

from __future__ import annotations

import copy
import inspect
import math
import time
from collections.abc import Iterable
from dataclasses import fields

import torch
from torch import nn

from rlwg.training.options import AdamWOptions, LRScheduleOptions, check_renamed_hparams


def warmup_cosine(step: int, warmup_steps: int, progress: float, floor: float) -> float:
    """The learning-rate factor of a linear warm-up then a cosine to ``floor``: at optimizer step ``step``
    ``min(1, (step + 1) / warmup_steps) * (floor + (1 - floor) (1 + cos(pi min(1, progress))) / 2)``
    (no warm-up when ``warmup_steps <= 0``); ``progress`` is the fraction of the horizon gone (steps or
    wall clock, the caller's choice), past 1 the factor stays at ``floor``."""
    warm = min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0
    cosine = 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))
    return warm * (floor + (1.0 - floor) * cosine)


class WallClock:
    """Seconds of training a wall-clock schedule has seen: ``offset`` (earlier fits, restored from a
    checkpoint) plus this fit's, counted from :meth:`start` (its first training step)."""

    def __init__(self) -> None:
        self.offset = 0.0
        self._start: float | None = None

    def start(self) -> None:
        """Start counting this fit's seconds; a no-op while counting."""
        if self._start is None:
            self._start = time.monotonic()

    def reset(self, offset: float | None = None) -> None:
        """Stop counting this fit's seconds (the next :meth:`start` begins again); ``offset`` replaces
        the earlier fits' seconds."""
        self._start = None
        if offset is not None:
            self.offset = offset

    @property
    def elapsed(self) -> float:
        now = 0.0 if self._start is None else time.monotonic() - self._start
        return self.offset + now


class LRSchedule:
    """The learning-rate factor of a training stage at optimizer step ``k`` (:class:`LRScheduleOptions`).

    A linear warm-up ``w(k) = min(1, (k + 1) / warmup_steps)`` (1 when ``warmup_steps <= 0``), then
    ``"constant"``: ``w(k)``; or ``"cosine"``: :func:`warmup_cosine` down to ``min_lr_ratio``, whose
    progress is ``clock.elapsed / seconds`` when ``seconds`` is given (rank 0's clock under DDP), else
    ``k / steps``, else ``k`` over the trainer's ``estimated_stepping_batches``.
    The owning module starts ``clock`` at its first training step.
    """

    def __init__(self, options: LRScheduleOptions = LRScheduleOptions()):
        self.options = options
        self.clock = WallClock()

    def factor(self, step: int, horizon_steps: float | None = None, elapsed_s: float | None = None) -> float:
        """The factor on ``lr`` at optimizer step ``step``, ``elapsed_s`` seconds into the wall-clock
        schedule or ``horizon_steps`` the step horizon of the cosine."""
        o = self.options
        if o.kind == "constant":
            return min(1.0, (step + 1) / o.warmup_steps) if o.warmup_steps > 0 else 1.0
        progress = elapsed_s / o.seconds if o.seconds is not None else step / horizon_steps
        return warmup_cosine(step, o.warmup_steps, progress, o.min_lr_ratio)

    def configure(self, optimizer: torch.optim.Optimizer, module):
        """What ``module.configure_optimizers`` returns: ``optimizer`` alone for a constant lr without
        warm-up, else with a per-step ``LambdaLR`` of :meth:`factor`."""
        o = self.options
        if o.kind == "constant" and o.warmup_steps <= 0:
            return optimizer
        horizon = None
        if o.kind == "cosine" and o.seconds is None:
            horizon = o.steps or module.trainer.estimated_stepping_batches
            if not math.isfinite(horizon):
                raise ValueError(
                    "schedule.kind='cosine' needs a horizon: the trainer's estimated_stepping_batches is "
                    "infinite (max_steps -1 with max_time only?); set schedule.seconds (e.g. max_time "
                    "in seconds) or schedule.steps, or give the trainer max_steps"
                )

        def scale(step: int) -> float:  # a plain function: LambdaLR's state_dict leaves it out
            elapsed = self.elapsed_s(module._trainer) if o.seconds is not None else None
            return self.factor(step, horizon, elapsed)

        schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, scale)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}

    def elapsed_s(self, trainer=None) -> float:
        """The clock's seconds; under several processes rank 0's, so that every rank uses one lr."""
        elapsed = self.clock.elapsed
        if trainer is not None and trainer.world_size > 1:
            elapsed = float(trainer.strategy.broadcast(elapsed, src=0))
        return elapsed


def build_adamw(modules: Iterable[nn.Module], options: AdamWOptions = AdamWOptions()) -> torch.optim.AdamW:
    """AdamW with ``options`` over the trainable parameters of ``modules``; fused when they all live on CUDA.

    Weight decay applies to matrices only: decaying biases and the learned null-action embedding
    would pull them toward 0 for no regularising benefit.
    """
    params = [p for m in modules for p in m.parameters() if p.requires_grad]
    if not params:
        raise ValueError("build_adamw: no trainable parameters in the given modules")
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    o = options
    groups = [{"params": decay, "weight_decay": o.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    fused = all(p.is_cuda for p in params)
    return torch.optim.AdamW(groups, lr=o.lr, betas=tuple(o.betas), eps=o.eps, fused=fused)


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


def save_hparams(module, ignore: Iterable[str], options) -> None:
    """``module.save_hyperparameters()`` from its ``__init__`` (the caller): the constructor's arguments less
    ``ignore``, and each option group (a field of the dataclass ``options``, an :class:`Options`) as a plain
    dict (checkpoints and loggers hold plain values, and the module takes a dict back)."""
    frame = inspect.currentframe().f_back
    groups = [f.name for f in fields(options)]
    module.save_hyperparameters(ignore=[*ignore, *groups], frame=frame)
    plain = {name: getattr(options, name).as_dict() for name in groups}
    module.save_hyperparameters({**module.hparams, **plain}, frame=frame)


class GroupedOptions:
    """A LightningModule whose options were grouped after checkpoints with flat ones were written:
    ``RENAMED_OPTIONS`` maps each old flat name to its ``"group.field"`` (the CLI's answer to an old name
    quotes it), and loading or resuming a checkpoint whose flat hparams differ from the module's options
    is refused by name (Lightning would drop them silently)."""

    RENAMED_OPTIONS: dict[str, str] = {}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        stored = checkpoint.get("hyper_parameters") or {}
        check_renamed_hparams(type(self).__name__, stored, self.RENAMED_OPTIONS, self.hparams)
