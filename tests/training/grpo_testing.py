"""Builders shared by the GRPO tests: a GRPOModule from a test's base options, a quiet CPU trainer, and the
check that FSDP2 on one process trains exactly what a single device trains."""

from __future__ import annotations

from collections.abc import Callable

import lightning as L
import torch
from torch.utils.data import Dataset

from rlwg.training.grpo import GRPOModule

GROUPS = ("sampler", "advantage", "update")
DIST_ENV = ("MASTER_ADDR", "MASTER_PORT", "WORLD_SIZE", "RANK", "LOCAL_RANK", "NODE_RANK")


def grpo_module(base: dict, **overrides) -> GRPOModule:
    """``GRPOModule(**base)`` with ``overrides``; an override of an option group (``sampler={...}``) changes
    only the fields it names, the base's other fields of that group stay."""
    kwargs = {k: dict(v) if k in GROUPS else v for k, v in base.items()}
    for key, value in overrides.items():
        kwargs[key] = {**kwargs.get(key, {}), **value} if key in GROUPS else value
    return GRPOModule(**kwargs)


def cpu_trainer(max_steps: int, **kw) -> L.Trainer:
    """A one-device CPU trainer that writes nothing and prints nothing unless ``kw`` asks."""
    kw.setdefault("enable_checkpointing", False)
    return L.Trainer(
        accelerator="cpu",
        devices=1,
        max_steps=max_steps,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        **kw,
    )


def assert_fsdp2_matches_single_device(fit: Callable[[object], GRPOModule], monkeypatch) -> None:
    """``fit(strategy)`` trains a fresh module and returns it; under ``ModelParallelStrategy`` on one process
    (FSDP2 over the blocks) the trained weights must equal the plain single-device run's."""
    from lightning.pytorch.strategies import ModelParallelStrategy

    # the strategy starts a one-process group; the environment it leaves must not reach later tests
    for key in DIST_ENV:
        monkeypatch.delenv(key, raising=False)
    plain = fit("auto")
    try:
        sharded = fit(ModelParallelStrategy(data_parallel_size=1, tensor_parallel_size=1))
    finally:
        if torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
    assert type(sharded.world_model).__name__.startswith("FSDP")
    for a, b in zip(plain.world_model.parameters(), sharded.world_model.parameters()):
        b = b.full_tensor() if hasattr(b, "full_tensor") else b
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-7)


class Brightness:
    """A test reward: higher for brighter generated frames, ``(N,)``; register a subclass with its name."""

    name = "brightness"
    higher_is_better = True

    def __call__(self, rollout, context, evaluation):
        return rollout.video[:, 1:].mean(dim=(1, 2, 3, 4))


class RandomContexts(Dataset):
    """Four contexts of ``T`` random ``H x W`` frames and small random actions; item ``i`` is drawn from seed
    ``seed + i``."""

    def __init__(self, T: int, H: int, W: int, seed: int = 0):
        self.T, self.H, self.W, self.seed = T, H, W, seed

    def __len__(self):
        return 4

    def __getitem__(self, i):
        g = torch.Generator().manual_seed(self.seed + i)
        return {
            "frames": torch.rand(self.T, 3, self.H, self.W, generator=g),
            "actions": 0.1 * torch.randn(self.T - 1, 6, generator=g),
            "index": i,
        }
