"""The policy network's plumbing for GRPO: loading it by name, checking that a reference has its
architecture, compiling, checkpointing and sharding its transformer blocks, and drawing its rollouts
as the sampler options say."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from rlwg.diffusion import Trajectory, concat_trajectories, rollout
from rlwg.training.grpo_options import SamplerOptions

__all__ = [
    "build_networks",
    "freeze_untrained",
    "check_reference",
    "export_metadata",
    "load_policy",
    "policy_modules",
    "prepare_blocks",
    "sample_groups",
    "trainable_parameters",
    "transformer_blocks",
]


def load_policy(name: str) -> nn.Module:
    """A preset name builds fresh weights; anything else goes through ``rlwg.models.load_world_model``
    (shipped names, exported ``.safetensors``, ``.ckpt``), which returns it frozen, so it is thawed here."""
    from rlwg.models import ACTIONDIT_PRESETS, build_world_model, load_world_model

    if name in ACTIONDIT_PRESETS:
        return build_world_model(name)
    return load_world_model(name).requires_grad_(True)


def check_reference(policy: nn.Module, reference: nn.Module) -> None:
    """A clear error unless ``reference`` has the architecture of ``policy``: the same class, the same
    ``config`` (latent channels, patch size, compressions, parametrisation, ...) when both keep one,
    and the same parameter and buffer names and shapes (so the same latent shape)."""
    if not isinstance(reference, nn.Module):
        raise TypeError(f"reference_model must be a world model (nn.Module) or a name, got {type(reference)}")
    if type(policy) is not type(reference):
        raise ValueError(
            f"reference_model is a {type(reference).__name__}, the policy a {type(policy).__name__}: "
            "the KL anchor must have the policy's architecture"
        )
    a, b = getattr(policy, "config", None), getattr(reference, "config", None)
    if isinstance(a, dict) and isinstance(b, dict) and a != b:
        diff = {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}
        raise ValueError(f"reference_model's config differs from the policy's (policy, reference): {diff}")
    shapes_p = {k: tuple(v.shape) for k, v in policy.state_dict().items()}
    shapes_r = {k: tuple(v.shape) for k, v in reference.state_dict().items()}
    if shapes_p != shapes_r:
        diff = [
            f"{k}: {shapes_p.get(k)} vs {shapes_r.get(k)}"
            for k in sorted(set(shapes_p) | set(shapes_r))
            if shapes_p.get(k) != shapes_r.get(k)
        ]
        raise ValueError(
            f"reference_model's parameters differ from the policy's ({len(diff)} tensors, policy vs "
            f"reference): {'; '.join(diff[:5])}"
        )


def build_networks(
    world_model, reference_model, geometry_evaluator, autoencoder, lora, kl_beta: float, trained=None
):
    """``GRPOModule``'s networks from its arguments, in this order (a preset's fresh weights and LoRA's
    initialisation draw from the global generator): the policy (a name loaded by :func:`load_policy`), the
    reference (likewise, checked by :func:`check_reference`), the geometry evaluator (a name of shipped
    ``TinyGeometryNet`` weights), the autoencoder (default ``PixelAutoencoder``), LoRA adapters on the
    policy (``lora``, a ``LoRAConfig`` or ``None``); ``trained`` (``UpdateOptions.trained_parameters``)
    leaves only the matching parameters trainable (:func:`freeze_untrained`). Returns the policy in train
    mode, the frozen autoencoder and evaluator, and the frozen reference policy: the given reference, else
    (``kl_beta > 0``, no LoRA) a frozen copy of the policy as given, else ``None`` (with LoRA the
    reference is the policy with its adapters off)."""
    from rlwg.training.common import freeze, frozen_copy
    from rlwg.training.lora import add_lora

    if isinstance(world_model, str):
        world_model = load_policy(world_model)
    if isinstance(reference_model, str):
        reference_model = load_policy(reference_model)
    if reference_model is not None:
        check_reference(world_model, reference_model)
    if isinstance(geometry_evaluator, str):
        from rlwg.evaluators.tiny_geometry import load_pretrained

        geometry_evaluator = load_pretrained(geometry_evaluator)
    if autoencoder is None:
        from rlwg.models import PixelAutoencoder

        autoencoder = PixelAutoencoder()
    world_model = world_model.train()
    autoencoder, geometry_evaluator = freeze(autoencoder), freeze(geometry_evaluator)
    if lora is not None:
        add_lora(world_model, lora)
    if trained is not None:
        freeze_untrained(world_model, trained)
    reference = None
    if reference_model is not None:
        reference = freeze(reference_model)
    elif kl_beta > 0 and lora is None:
        reference = frozen_copy(world_model)
    return world_model, autoencoder, geometry_evaluator, reference


def freeze_untrained(world_model: nn.Module, pattern: str) -> list[str]:
    """In place: only the parameters of ``world_model`` whose names ``pattern`` matches from the start
    (``re.match``) keep ``requires_grad``; returns their names, in order. A clear error if it matches
    none."""
    import re

    names = [n for n, _ in world_model.named_parameters()]
    kept = {n for n in names if re.match(pattern, n)}
    if not kept:
        raise ValueError(
            f"update.trained_parameters {pattern!r} matches none of the world model's {len(names)} parameter "
            f"names (e.g. {', '.join(names[:3])}): match the start of a name, e.g. 'blocks\\.'"
        )
    for n, p in world_model.named_parameters():
        p.requires_grad_(n in kept)
    return [n for n in names if n in kept]


def transformer_blocks(net: nn.Module) -> nn.ModuleList:
    blocks = getattr(net, "blocks", None)
    if not isinstance(blocks, nn.ModuleList):
        raise ValueError(
            f"{type(net).__name__} has no `blocks` ModuleList to shard or checkpoint; "
            "FSDP2 and activation checkpointing wrap the transformer blocks"
        )
    return blocks


def prepare_blocks(
    nets: Sequence[nn.Module], compile_blocks: bool, activation_checkpointing: bool, mesh=None
) -> None:
    """In place, on each of ``nets``: ``torch.compile`` each transformer block (``nn.Module.compile``, no
    module replaced), wrap each in activation checkpointing, and, given a device ``mesh`` (Lightning's
    ``ModelParallelStrategy``), FSDP2 over the blocks and the root with bf16 parameters and fp32
    gradient reduction on the GPU (Table 5: bfloat16). Calling it again changes nothing."""
    if compile_blocks:
        for net in nets:
            for block in transformer_blocks(net):
                if getattr(block, "_compiled_call_impl", None) is None:
                    block.compile()
    if activation_checkpointing:
        from torch.distributed.algorithms._checkpoint.checkpoint_wrapper import checkpoint_wrapper

        for net in nets:
            blocks = transformer_blocks(net)
            for i, block in enumerate(blocks):
                if not type(block).__name__.startswith("CheckpointWrapper"):
                    blocks[i] = checkpoint_wrapper(block)
    if mesh is None:
        return
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    dp_mesh = (
        mesh["data_parallel"] if mesh.mesh_dim_names and "data_parallel" in mesh.mesh_dim_names else mesh
    )
    mp = None
    if dp_mesh.device_type == "cuda":
        mp = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
    kwargs = {"mesh": dp_mesh} if mp is None else {"mesh": dp_mesh, "mp_policy": mp}
    for net in nets:
        for block in transformer_blocks(net):
            fully_shard(block, **kwargs)
        fully_shard(net, **kwargs)


@torch.no_grad()
def sample_groups(
    world_model: nn.Module,
    autoencoder: nn.Module,
    frames: torch.Tensor,
    actions: torch.Tensor,
    group_size: int,
    sampler: SamplerOptions,
    seeds: Sequence[int],
) -> Trajectory:
    """``group_size`` SDE rollouts (``rlwg.diffusion.rollout`` as ``sampler`` says) per context of
    ``frames (B, T, 3, H, W)`` (its frame 0) and ``actions (B, T-1, 6)``, context ``b`` from ``seeds[b]``,
    ``sampler.batch_size`` contexts per sampler call; rollout ``i`` is of context ``i // group_size``.
    The policy runs in eval mode and is left in the mode it was in."""
    s = sampler
    if frames.ndim != 5 or actions.ndim != 3 or frames.shape[0] != actions.shape[0]:
        raise ValueError(
            "a GRPO batch needs frames (B, T, 3, H, W) and actions (B, T-1, 6), got "
            f"{tuple(frames.shape)} and {tuple(actions.shape)}"
        )
    B = frames.shape[0]
    if len(seeds) != B:
        raise ValueError(f"sample needs one seed per context ({B}), got {len(seeds)}")
    per_call = s.batch_size or B
    was_training = world_model.training
    world_model.eval()
    try:
        parts = [
            rollout(
                world_model,
                autoencoder,
                frames[lo : lo + per_call, 0],
                actions[lo : lo + per_call],
                group_size,
                num_steps=s.num_steps,
                shift=s.shift,
                eta=s.eta,
                noise_form=s.noise_form,
                cfg_scale=s.cfg_scale,
                same_noise=s.same_noise,
                seed=list(seeds[lo : lo + per_call]),
                sde_steps=s.sde_steps,
            )
            for lo in range(0, B, per_call)
        ]
    finally:
        world_model.train(was_training)
    return concat_trajectories(parts)


def policy_modules(world_model: nn.Module) -> list[nn.Module]:
    """The modules trained: ``world_model.trainable_modules()`` where it defines it, else the whole model."""
    if hasattr(world_model, "trainable_modules"):
        return list(world_model.trainable_modules())
    return [world_model]


def trainable_parameters(modules: Sequence[nn.Module]) -> list[nn.Parameter]:
    """The parameters of ``modules`` that require grad, each once; a clear error if there are none."""
    seen, params = set(), []
    for module in modules:
        for p in module.parameters():
            if p.requires_grad and id(p) not in seen:
                seen.add(id(p))
                params.append(p)
    if not params:
        raise ValueError("the world model has no trainable parameters: check trainable_modules()")
    return params


def export_metadata(h, o, source: str, global_step: int, iterations: int) -> dict:
    """The metadata an exported GRPO policy carries: the run's stage, steps and iterations, the model it
    started from and its KL anchor, LoRA, the training options and the sampling it was trained with
    (``h``: the module's hparams, ``o``: its ``GRPOOptions``)."""
    return {
        "stage": "grpo",
        "global_step": global_step,
        # GRPO iterations since the SFT model, those of the runs this one continues included
        "iterations": iterations,
        "start_iteration": int(h.start_iteration),
        "source": source,
        # the KL anchor: the separately loaded model, else the policy as given (None: no KL term)
        "reference": h.get("reference_model") or (source if o.update.kl_beta > 0 else None),
        "lora": h.lora,
        "training": {
            "rewards": [r if isinstance(r, str) else dict(r) for r in h.rewards],
            "advantage_source": o.advantage.source,
            "kl_form": o.update.kl_form,
            "kl_beta": o.update.kl_beta,
            "lr": o.update.lr,
            "group_size": h.group_size,
            "seed": o.sampler.seed,
        },
        "sampling": {
            "num_steps": o.sampler.num_steps,
            "shift": o.sampler.shift,
            "cfg_scale": o.sampler.cfg_scale,
        },
    }
