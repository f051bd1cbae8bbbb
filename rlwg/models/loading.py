"""The one loader of a world model from anything rlwg writes: a shipped name, an export, a Lightning .ckpt."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = ["load_world_model"]


def load_world_model(
    source: str | Path, *, device: str | torch.device = "cpu", use_ema: bool = True
) -> nn.Module:
    """A world model in eval mode with frozen parameters, from:

    - a shipped name (``"sft_default"``) or an exported ``.safetensors`` (``load_pretrained``);
    - a Lightning ``.ckpt`` of ``SFTModule`` or ``GRPOModule`` that records ``world_model_config``: that
      architecture and its constructor arguments are rebuilt exactly, and the EMA weights are taken when
      the run kept them and ``use_ema`` is set;
    - an older ``.ckpt`` without that record: every ``ACTIONDIT_PRESETS`` preset is tried against each
      submodule's weights (the policy first) and the one that loads strictly is used, which cannot tell
      constructor options such as ``parametrisation`` apart.
    """
    from rlwg.files import load_torch
    from rlwg.models.action_dit import ACTIONDIT_PRESETS
    from rlwg.models.pretrained import ARCHITECTURES, load_pretrained

    path = Path(source)
    if path.suffix != ".ckpt":
        return load_pretrained(source, device=device).requires_grad_(False)
    ckpt = load_torch(path, map_location="cpu", weights_only=False)
    if "world_model_config" in ckpt:
        config = ckpt["world_model_config"]
        model = ARCHITECTURES[config["architecture"]](**config["model_kwargs"])
        state = _state_dict(ckpt, path)
        prefix = (
            "ema.module." if use_ema and any(k.startswith("ema.module.") for k in state) else "world_model."
        )
        model.load_state_dict({k.removeprefix(prefix): v for k, v in state.items() if k.startswith(prefix)})
        return model.requires_grad_(False).to(device).eval()
    hp = ckpt.get("hyper_parameters", {}) or {}
    presets = [hp["preset"]] if hp.get("preset") in ACTIONDIT_PRESETS else list(ACTIONDIT_PRESETS)
    for state in _submodule_states(ckpt, path):
        for preset in presets:
            model = ACTIONDIT_PRESETS[preset](**(hp.get("model_kwargs") or {}))
            try:
                model.load_state_dict({k: v.float() for k, v in state.items()}, strict=True)
            except RuntimeError:
                continue
            return model.requires_grad_(False).to(device).eval()
    raise ValueError(
        f"no ActionDiT preset of {sorted(ACTIONDIT_PRESETS)} matches the weights in {path}; export the model "
        "with rlwg.models.save_pretrained (which records preset and model_kwargs) and pass the .safetensors"
    )


def _state_dict(ckpt: dict[str, Any], path: Path) -> dict[str, torch.Tensor]:
    state = ckpt.get("state_dict")
    if not isinstance(state, dict):
        raise ValueError(f"{path} is not a Lightning checkpoint (no 'state_dict')")
    return state


def _submodule_states(ckpt: dict[str, Any], path: Path) -> list[dict[str, torch.Tensor]]:
    """Candidate world-model state dicts of a Lightning checkpoint, one per top-level submodule prefix."""
    state = _state_dict(ckpt, path)
    prefixes = sorted({k.split(".", 1)[0] for k in state if "." in k})
    # the policy comes first: GRPO holds it as `world_model`, beside a frozen `reference` copy
    prefixes.sort(key=lambda p: (p != "world_model", p != "model", p))
    return [{k[len(p) + 1 :]: v for k, v in state.items() if k.startswith(p + ".")} for p in prefixes]
