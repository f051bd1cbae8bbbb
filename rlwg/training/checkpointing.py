"""Checkpoints a run can always resume from: written whole, ``last.ckpt`` at the newest step, resume settings
honoured.

- :class:`AtomicCheckpointIO` writes each checkpoint to a temp file beside it and renames it into place
  (``rlwg.files``), so a kill mid-write leaves the previous checkpoint intact and no temp elsewhere
  (Lightning's default stages the bytes in ``$TMPDIR``); loading names the file when it is unreadable.
  Each entry of the archive carries the CRC-32 of its bytes, written with it and checked before a
  resume or a load reads it (:func:`rlwg.files.check_zip_crc`): a damaged checkpoint is refused.
- :class:`ResumeGuard` installs that IO, deletes the temps a killed run left in the checkpoint folders,
  rewrites every ``ModelCheckpoint``'s ``last.ckpt`` after each ``every_n_steps`` training steps whatever
  its ``monitor``, and again after each validation (Lightning refreshes it only with a top-k save, so a
  run whose monitored value stops improving would resume from an early step), and on resume applies the
  optimizer options the module was given (``lr``, ``weight_decay``, ``betas``, ``eps``: the hparams'
  AdamW group, ``optimizer`` or GRPO's ``update``, or flat hparams) to the restored optimizer: the run
  records and uses one value. A resume whose train loader has another layout than the
  checkpoint's (batch size, data set size, shuffle, seed, drop_last) is refused: the restored data
  position would point at other samples.

``python -m rlwg.fit`` adds a ``ResumeGuard`` to every run whose config lists none.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.plugins.io.torch_io import TorchCheckpointIO
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.utilities import rank_zero_info

from rlwg.files import atomic_file, load_torch, remove_stale_temps

__all__ = ["AtomicCheckpointIO", "ResumeGuard", "check_resume_checkpoint"]

# Optimizer options the restored optimizer state carries (so it would keep the checkpoint's value), each
# both a module hyperparameter (of its AdamW group, OPTIMIZER_GROUPS, or flat) and a param-group key.
OPTIMIZER_OPTIONS = ("lr", "weight_decay", "betas", "eps")
OPTIMIZER_GROUPS = ("optimizer", "update")


def _optimizer_hparams(hparams) -> dict:
    """The optimizer options of a module's hparams: its AdamW group's (``optimizer``, GRPO's ``update``)
    where it has one, else its flat ones (a module without groups, a checkpoint written before them)."""
    for group in OPTIMIZER_GROUPS:
        value = hparams.get(group)
        if hasattr(value, "get") and "lr" in value:
            return dict(value)
    return dict(hparams)


RESUME_REMEDY = (
    "resume from another checkpoint (the ModelCheckpoint folder keeps last.ckpt and the top-k files)"
)


class AtomicCheckpointIO(TorchCheckpointIO):
    """``torch.save`` into a temp beside ``path``, then an atomic rename; load errors name the file."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options, got {storage_options!r}")
        crc = torch.serialization.get_crc32_options()
        torch.serialization.set_crc32_options(True)  # the content check of every load needs them
        try:
            with atomic_file(path) as tmp:
                torch.save(checkpoint, tmp)
        finally:
            torch.serialization.set_crc32_options(crc)

    def load_checkpoint(self, path, map_location=lambda storage, loc: storage, weights_only=None) -> dict:
        return load_torch(path, remedy=RESUME_REMEDY, map_location=map_location, weights_only=weights_only)


def check_resume_checkpoint(path: str | os.PathLike, module: LightningModule) -> None:
    """Raise, naming ``path``, unless it is a readable, undamaged Lightning checkpoint whose weights fit
    ``module``.

    Checks every entry's CRC-32 (one read of the file), then reads it memory-mapped, before the trainer
    writes anything for the resumed run. A folder
    (a distributed checkpoint of ``ModelParallelStrategy``) is left to Lightning's own checks.
    """
    if Path(path).is_dir():
        return
    checkpoint = load_torch(path, remedy=RESUME_REMEDY, map_location="cpu", mmap=True, weights_only=False)
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint or "loops" not in checkpoint:
        raise ValueError(
            f"{path} is not a Lightning training checkpoint (no 'state_dict' / 'loops'); an exported "
            ".safetensors continues a run through the module's options (world_model=..., start_iteration)"
        )
    # Only a checkpoint sharing no weight name is refused here: modules may add weights in configure_model,
    # and Lightning's strict load names any partial mismatch.
    expected, stored = set(module.state_dict()), set(checkpoint["state_dict"])
    if expected and not expected & stored:
        raise ValueError(
            f"{path} holds the weights of another model than the configured {type(module).__name__} (no "
            f"weight name in common, e.g. {sorted(stored)[:2]} vs {sorted(expected)[:2]}); resume with the "
            "config of the run that wrote it"
        )


class ResumeGuard(Callback):
    """Keeps a run resumable: see the module docstring. ``every_n_steps``: how often ``last.ckpt`` is
    rewritten (1: after every training step, so a resume redoes no work)."""

    def __init__(self, every_n_steps: int = 1) -> None:
        if isinstance(every_n_steps, bool) or not isinstance(every_n_steps, int) or every_n_steps < 1:
            raise ValueError(f"ResumeGuard every_n_steps must be an integer >= 1, got {every_n_steps!r}")
        self.every_n_steps = every_n_steps
        self._restored_hparams: dict | None = None
        self._restored_layout: dict | None = None
        self._layout: dict | None = None

    def setup(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        if type(trainer.strategy.checkpoint_io) is TorchCheckpointIO:
            trainer.strategy.checkpoint_io = AtomicCheckpointIO()

    def on_fit_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        for cb in _checkpoint_callbacks(trainer):
            if cb.dirpath:
                for path in remove_stale_temps(cb.dirpath):
                    rank_zero_info(f"removed {path}, the temp of a checkpoint write that was interrupted")

    def on_load_checkpoint(self, trainer: Trainer, pl_module: LightningModule, checkpoint: dict) -> None:
        self._restored_hparams = dict(checkpoint.get("hyper_parameters") or {})

    def state_dict(self) -> dict:
        return {"train_loader": self._layout}

    def load_state_dict(self, state_dict: dict) -> None:
        self._restored_layout = state_dict.get("train_loader")

    def on_train_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._layout = _loader_layout(trainer.train_dataloader)
        before, self._restored_layout = self._restored_layout, None
        changed = {
            k: (before[k], v)
            for k, v in (self._layout or {}).items()
            if k in (before or {}) and before[k] != v
        }
        if changed:
            raise ValueError(
                "--ckpt_path: the checkpoint's train loader had "
                + ", ".join(f"{k} = {old!r}" for k, (old, _) in changed.items())
                + ", this run's has "
                + ", ".join(f"{k} = {new!r}" for k, (_, new) in changed.items())
                + ": the restored data position would point at other samples; resume with the checkpoint's "
                "data settings, or start a new run"
            )
        if self._restored_hparams is None:
            return
        before, now = _optimizer_hparams(self._restored_hparams), _optimizer_hparams(pl_module.hparams)
        self._restored_hparams = None
        for name in OPTIMIZER_OPTIONS:
            if name in before and name in now and _differ(before[name], now[name]):
                _apply(trainer, name, before[name], now[name])
                rank_zero_info(
                    f"resumed with {name} = {now[name]!r} (the checkpoint's run used {before[name]!r}): "
                    "applied to the restored optimizer"
                )

    def on_train_batch_end(
        self, trainer: Trainer, pl_module: LightningModule, outputs, batch, batch_idx
    ) -> None:
        if trainer.global_step % self.every_n_steps == 0:
            self._refresh_last(trainer)

    def on_validation_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if not trainer.sanity_checking and trainer.state.fn == "fit":
            self._refresh_last(trainer)  # the state after validation (the monitors' records included)

    def _refresh_last(self, trainer: Trainer) -> None:
        for cb in _checkpoint_callbacks(trainer):
            if not cb.save_last or cb._last_global_step_saved == trainer.global_step:
                continue  # off, or ModelCheckpoint itself has just written last.ckpt of this step
            # ModelCheckpoint skips its top-k save at a step it believes saved: keep its bookkeeping
            step_saved, file_saved = cb._last_global_step_saved, cb._last_checkpoint_saved
            candidates = cb._monitor_candidates(trainer)
            if cb.save_last == "link":  # a link would point at the newest top-k file, an older state
                cb.last_model_path = cb.last_model_path or cb.format_checkpoint_name(
                    candidates, cb.CHECKPOINT_NAME_LAST
                )
                trainer.save_checkpoint(cb.last_model_path, cb.save_weights_only)
            else:
                cb._save_last_checkpoint(trainer, candidates)
            cb._last_global_step_saved, cb._last_checkpoint_saved = step_saved, file_saved


def _loader_layout(loader) -> dict | None:
    """What a train loader's saved position (epoch, batches) means, for a plain or resumable DataLoader."""
    if not isinstance(loader, torch.utils.data.DataLoader):
        return None  # several loaders or an iterable of the user's own: nothing general to compare
    layout = {"batch_size": loader.batch_size, "drop_last": loader.drop_last}
    try:
        layout["num_samples"] = len(loader.dataset)
    except TypeError:  # an iterable data set
        pass
    for key in ("shuffle", "seed"):
        if hasattr(loader.sampler, key):
            layout[key] = getattr(loader.sampler, key)
    return layout


def _checkpoint_callbacks(trainer: Trainer) -> list[ModelCheckpoint]:
    return [cb for cb in trainer.callbacks if isinstance(cb, ModelCheckpoint)]


def _differ(a, b) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return [float(x) for x in a] != [float(x) for x in b]
    return a != b


def _apply(trainer: Trainer, key: str, old, new) -> None:
    """Set ``key`` to ``new`` in every restored param group that holds ``old`` (a group with another value,
    such as the no-decay group's weight decay of 0, keeps it); the learning rate is scaled instead, so a
    scheduler's current factor and per-group ratios carry over."""
    ratio = float(new) / float(old) if key == "lr" and old else None
    for optimizer in trainer.optimizers:
        for group in optimizer.param_groups:
            if ratio is not None:
                group["lr"] *= ratio
                if "initial_lr" in group:
                    group["initial_lr"] *= ratio
            elif key == "lr" or not _differ(group.get(key), old):
                group[key] = tuple(new) if isinstance(new, list) else new
    if key == "lr":
        for config in trainer.lr_scheduler_configs:
            base = getattr(config.scheduler, "base_lrs", None)
            if base is not None:
                config.scheduler.base_lrs = [b * ratio if ratio is not None else float(new) for b in base]
