"""Shipped world-model weights: ``safetensors`` for the tensors, a JSON beside it for the architecture.

``rlwg/weights/<name>.safetensors`` holds the (EMA) weights, stored in half precision to keep the
package small; ``<name>.json`` holds ``{"architecture", "model_kwargs", "dtype", ...}`` plus
whatever the exporter recorded (preset, sampling defaults, training command, metrics).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from rlwg.models.action_dit import ACTIONDIT_PRESETS, ActionDiT

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
ARCHITECTURES = {"ActionDiT": ActionDiT}


def build_world_model(preset: str, model_kwargs: dict | None = None) -> nn.Module:
    """A freshly initialised world model of a named preset (``ACTIONDIT_PRESETS``)."""
    if preset not in ACTIONDIT_PRESETS:
        raise ValueError(f"unknown world-model preset {preset!r}; choose one of {sorted(ACTIONDIT_PRESETS)}")
    return ACTIONDIT_PRESETS[preset](**(model_kwargs or {}))


def _resolve(name_or_path: str | Path) -> tuple[Path, Path]:
    path = Path(name_or_path)
    if path.suffix in (".safetensors", ".json"):
        stem = path.with_suffix("")
    elif len(path.parts) > 1 or path.with_suffix(".safetensors").exists():
        stem = path
    else:
        stem = WEIGHTS_DIR / str(name_or_path)
    weights, config = stem.with_suffix(".safetensors"), stem.with_suffix(".json")
    if not weights.exists() or not config.exists():
        shipped = sorted(p.stem for p in WEIGHTS_DIR.glob("*.safetensors"))
        raise FileNotFoundError(
            f"no pretrained world model at {weights} (+ .json); shipped names: {shipped}, "
            "or pass the path of an exported .safetensors file"
        )
    return weights, config


def save_pretrained(
    model: nn.Module, path: str | Path, *, metadata: dict | None = None, dtype: torch.dtype = torch.float16
) -> tuple[Path, Path]:
    """Write ``<path>.safetensors`` (tensors cast to ``dtype``) and ``<path>.json``; returns both paths."""
    name = type(model).__name__
    if name not in ARCHITECTURES or not hasattr(model, "config"):
        raise TypeError(f"save_pretrained exports {sorted(ARCHITECTURES)} models, got {name}")
    stem = Path(path).with_suffix("")
    stem.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to("cpu", dtype).contiguous() for k, v in model.state_dict().items()}
    save_file(tensors, str(stem.with_suffix(".safetensors")))
    config = {"architecture": name, "model_kwargs": model.config, "dtype": str(dtype).removeprefix("torch.")}
    config.update(metadata or {})
    stem.with_suffix(".json").write_text(json.dumps(config, indent=2, sort_keys=True) + "\n")
    return stem.with_suffix(".safetensors"), stem.with_suffix(".json")


def read_pretrained_config(name_or_path: str | Path = "sft_default") -> dict:
    return json.loads(_resolve(name_or_path)[1].read_text())


def load_pretrained(
    name_or_path: str | Path = "sft_default", *, device: str | torch.device = "cpu", dtype=torch.float32
) -> nn.Module:
    """The world model of a shipped name (``"sft_default"``) or an exported path, in eval mode."""
    weights, config_path = _resolve(name_or_path)
    config = json.loads(config_path.read_text())
    model = ARCHITECTURES[config["architecture"]](**config["model_kwargs"])
    model.load_state_dict({k: v.to(dtype) for k, v in load_file(str(weights)).items()})
    return model.to(device=device, dtype=dtype).eval()
