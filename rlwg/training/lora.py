"""LoRA for GRPO through ``peft`` (``pip install 'rlwg[lora]'``): adapters, adapters-off reference, export.

Full fine-tuning is the paper's setting and the default; LoRA is the option for a model whose second
copy (the frozen reference policy of the KL term) does not fit. Each targeted ``nn.Linear`` of the world
model gets a low-rank update,

    W x + b  ->  W x + b + (alpha / r) B A x,    A (r, in), B (out, r), B = 0 at init,

so the adapted model starts equal to the base model, and the base model is the same network with the
adapters switched off (:func:`adapters_disabled`): the reference policy costs no memory. The adapters are
injected in place (``peft.inject_adapter_in_model``), so the world model keeps its class, its
``blocks`` (what FSDP2 shards and activation checkpointing wraps) and its ``trainable_modules()``; only
the state-dict keys of the targeted layers change (``...qkv.base_layer.weight``,
``...qkv.lora_A.default.weight``), which is why a checkpoint of a LoRA run resumes into a LoRA module.

Modules listed in ``modules_to_save`` train in full (peft's ``ModulesToSaveWrapper``): the new action
MLPs of the Cosmos model, initialised at random, have no base function worth a low-rank update. The
wrapper keeps the original module beside the trained copy, so with the adapters off they too read as
before post-training (a second copy of those modules only, not of the model).

For export, :func:`merge_and_unload` folds ``(alpha / r) B A`` into ``W`` and puts the plain layers back,
and :func:`export_merged` writes the result in the format ``rlwg.models.load_pretrained`` (ActionDiT) or
``CosmosActionWorldModel.from_pretrained`` reads.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = [
    "DEFAULT_MODULES_TO_SAVE",
    "DEFAULT_TARGET_MODULES",
    "LoRAConfig",
    "adapters_disabled",
    "add_lora",
    "as_lora_config",
    "export_merged",
    "has_lora",
    "merge_and_unload",
    "merged_copy",
]

# peft full-matches a string against each module name: the attention projections and the MLP linears of
# the transformer blocks. The adaLN modulation, the embedders and the output layer stay frozen.
DEFAULT_TARGET_MODULES: dict[str, str] = {
    "ActionDiT": r"blocks\.\d+\.(attns\.\d+\.(qkv|proj)|mlp\.(0|2))",
    # attn2 (cross-attention) is exactly zero without text, so it is left out, as it is frozen in full SFT
    "CosmosActionWorldModel": (
        r"transformer\.transformer_blocks\.\d+\.(attn1\.(to_q|to_k|to_v|to_out\.0)|ff\.net\.(0\.proj|2))"
    ),
}
# Trained in full next to the adapters: the Cosmos action MLPs are new (random init, paper appendix).
DEFAULT_MODULES_TO_SAVE: dict[str, tuple[str, ...]] = {
    "ActionDiT": (),
    "CosmosActionWorldModel": ("action_embedder",),
}
ADAPTER_NAME = "default"


@dataclass
class LoRAConfig:
    """LoRA hyperparameters (a YAML mapping under ``GRPOModule``'s ``lora:``).

    Args:
        rank: ``r``, the rank of ``B A``.
        alpha: the update is scaled by ``alpha / rank``.
        dropout: dropout on the adapters' input in train mode. GRPO runs the policy in eval mode in both
            the rollout and the update (the ratio must be exactly 1 at the first update), so it is inert
            there; it matters only where the model is trained in train mode.
        target_modules: the adapted ``nn.Linear`` layers: a regular expression full-matched against
            module names, or a list of name suffixes (peft's rules); ``None`` takes
            ``DEFAULT_TARGET_MODULES`` of the model's class.
        modules_to_save: modules trained in full beside the adapters (name suffixes); ``None`` takes
            ``DEFAULT_MODULES_TO_SAVE`` of the model's class, ``[]`` trains adapters only.
    """

    rank: int = 16
    alpha: float = 32.0
    dropout: float = 0.0
    target_modules: str | list[str] | None = None
    modules_to_save: list[str] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.rank, int) or self.rank < 1:
            raise ValueError(f"lora rank must be an integer >= 1, got {self.rank!r}")
        if not self.alpha > 0:
            raise ValueError(f"lora alpha must be > 0, got {self.alpha!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"lora dropout must lie in [0, 1), got {self.dropout!r}")


def as_lora_config(value: LoRAConfig | dict[str, Any]) -> LoRAConfig:
    """A ``LoRAConfig`` from itself or from a dict of its fields; an unknown key is named in the error."""
    if isinstance(value, LoRAConfig):
        return value
    if not isinstance(value, dict):
        raise TypeError(f"lora must be a LoRAConfig or a dict of its fields, got {type(value).__name__}")
    known = {f.name for f in fields(LoRAConfig)}
    unknown = sorted(set(value) - known)
    if unknown:
        raise ValueError(f"unknown lora key(s) {unknown}; known keys: {sorted(known)}")
    return LoRAConfig(**value)


def _peft():
    try:
        import peft
    except ImportError as err:
        raise ImportError(
            "LoRA needs peft: install the extra with `pip install 'rlwg[lora]'` (or `pip install peft`)"
        ) from err
    return peft


def _adapter_types() -> tuple[type, ...]:
    """peft's layer types that switch between adapted and base behaviour."""
    from peft.tuners.tuners_utils import BaseTunerLayer
    from peft.utils.other import AuxiliaryTrainingWrapper

    return (BaseTunerLayer, AuxiliaryTrainingWrapper)


def _adapter_modules(model: nn.Module) -> list[tuple[str, nn.Module]]:
    """``(name, module)`` of the outermost adapter layers (LoRA layers and full-training wrappers); none
    without peft installed."""
    try:
        types = _adapter_types()
    except ImportError:
        return []
    found: list[tuple[str, nn.Module]] = []
    inside = None  # named_modules is pre-order: a found layer's submodules follow it directly
    for name, module in model.named_modules():
        if inside is not None and name.startswith(inside):
            continue
        if isinstance(module, types):
            found.append((name, module))
            inside = name + "."
    return found


def has_lora(model: nn.Module) -> bool:
    """Whether ``model`` holds peft adapter layers (False without peft installed)."""
    return bool(_adapter_modules(model))


def add_lora(model: nn.Module, config: LoRAConfig | dict[str, Any]) -> nn.Module:
    """Inject LoRA adapters into ``model`` in place and return it.

    Afterwards only the adapters (and the copies of ``modules_to_save``) require grad; every base
    parameter is frozen. ``B = 0``, so the model computes exactly what it computed before.
    """
    config = as_lora_config(config)
    peft = _peft()
    if has_lora(model):
        raise ValueError(f"{type(model).__name__} already holds LoRA adapters; add_lora applies once")
    arch = type(model).__name__
    targets = config.target_modules
    if targets is None:
        if arch not in DEFAULT_TARGET_MODULES:
            raise ValueError(
                f"no default LoRA target modules for {arch} (defaults exist for "
                f"{sorted(DEFAULT_TARGET_MODULES)}): set lora.target_modules to a regular expression or a "
                "list of nn.Linear name suffixes"
            )
        targets = DEFAULT_TARGET_MODULES[arch]
    keep = config.modules_to_save
    if keep is None:
        keep = list(DEFAULT_MODULES_TO_SAVE.get(arch, ()))
    peft_config = peft.LoraConfig(
        r=config.rank,
        lora_alpha=config.alpha,
        lora_dropout=config.dropout,
        target_modules=targets,
        modules_to_save=list(keep) or None,
        bias="none",
    )
    peft.inject_adapter_in_model(peft_config, model, adapter_name=ADAPTER_NAME)
    wrapped = {name for name, m in model.named_modules() if hasattr(m, "modules_to_save")}
    missing = [k for k in keep if not any(name == k or name.endswith("." + k) for name in wrapped)]
    if missing:
        raise ValueError(f"lora.modules_to_save {missing} matched no module of {arch}")
    return model


@contextmanager
def adapters_disabled(model: nn.Module) -> Iterator[nn.Module]:
    """Inside the block ``model`` is its base network: LoRA layers run their base layer only and the
    ``modules_to_save`` wrappers their original module. Used for the KL reference policy, under
    ``torch.no_grad``.

    peft's switch also flips the adapters' ``requires_grad``; every flag is restored on exit.
    """
    layers = _adapter_modules(model)
    if not layers:
        raise ValueError(f"{type(model).__name__} has no LoRA adapters to disable (call add_lora first)")
    flags = [(p, p.requires_grad) for p in model.parameters()]
    states = [(layer, layer.disable_adapters) for _, layer in layers]
    for layer, _ in states:
        layer.enable_adapters(False)
    try:
        yield model
    finally:
        for layer, disabled in states:
            layer.enable_adapters(not disabled)
        for p, flag in flags:
            p.requires_grad_(flag)


@torch.no_grad()
def merge_and_unload(model: nn.Module) -> nn.Module:
    """Fold the adapters into the base weights (``W <- W + (alpha / r) B A``) and restore the plain layers,
    in place; the ``modules_to_save`` wrappers give way to their trained copy. Returns ``model``, which
    then has the state-dict keys of the original architecture."""
    for name, layer in _adapter_modules(model):
        if hasattr(layer, "modules_to_save"):  # full-training wrapper: keep the trained copy
            plain = layer.modules_to_save[ADAPTER_NAME]
        else:
            layer.merge(adapter_names=[ADAPTER_NAME])
            plain = layer.get_base_layer()
        parent_name, _, child = name.rpartition(".")
        setattr(model.get_submodule(parent_name) if parent_name else model, child, plain)
    if "peft_config" in model.__dict__:
        del model.peft_config
    return model


def merged_copy(model: nn.Module) -> nn.Module:
    """A plain copy of ``model`` with its adapters merged; ``model`` itself keeps training."""
    return merge_and_unload(copy.deepcopy(model))


def export_merged(
    model: nn.Module, path: str | Path, *, metadata: dict | None = None, dtype: torch.dtype = torch.float32
) -> Path:
    """Write ``model`` (adapters merged when it holds any) as a plain world model; returns what was written.

    ActionDiT goes through ``rlwg.models.save_pretrained`` (``<path>.safetensors`` + ``.json``, read by
    ``load_pretrained`` and ``python -m rlwg.evaluate``), in float32 by default: a LoRA update is small
    next to ``W`` and half precision would round much of it away. A model with its own
    ``save_pretrained`` (Cosmos) writes its diffusers folder at ``path``.
    """
    if any(hasattr(p, "full_tensor") for p in model.parameters()):
        raise ValueError(
            "export_merged needs full (unsharded) parameters: under FSDP2 load the checkpoint in one process "
            "(GRPOModule.load_from_checkpoint) and export there"
        )
    plain = merged_copy(model) if has_lora(model) else model
    if hasattr(plain, "save_pretrained"):
        plain.save_pretrained(path)
        return Path(path)
    from rlwg.models.pretrained import save_pretrained

    weights, _ = save_pretrained(plain, path, metadata=metadata, dtype=dtype)
    return weights
