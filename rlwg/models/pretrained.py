"""Shipped world-model weights: ``safetensors`` for the tensors, a JSON beside it for the architecture.

``rlwg/weights/<name>.safetensors`` holds the (EMA) weights, stored in half precision to keep the
package small; ``<name>.json`` holds ``{"architecture", "model_kwargs", "dtype", "weights_sha256", ...}``
plus whatever the exporter recorded (preset, sampling defaults, training command, metrics).
``weights_sha256`` is the SHA-256 of the ``.safetensors`` file: a loader refuses weights whose bytes
differ (a damaged copy, or the weights of another export beside this ``.json``).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import save_file
from torch import nn

from rlwg.files import atomic_file, atomic_write_text, load_safetensors, read_json, sha256_file
from rlwg.models.action_dit import ACTIONDIT_PRESETS, GROWABLE_OPTIONS, ActionDiT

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
    model: nn.Module,
    path: str | Path,
    *,
    metadata: dict | None = None,
    dtype: torch.dtype = torch.float16,
    base: str | Path | None = None,
) -> tuple[Path, Path]:
    """Write ``<path>.safetensors`` (tensors cast to ``dtype``) and ``<path>.json`` (with the weights'
    ``weights_sha256``); returns both paths.

    ``base`` (a shipped name or an export of the same architecture): store the difference
    ``model - base`` instead of the weights, and the base's name and ``weights_sha256`` as ``delta_of``;
    :func:`load_pretrained` adds the base back. A fine-tuning update is small next to the weights, so in
    half precision the difference keeps it to 5e-4 of itself (3e-8 absolute below fp16's smallest normal,
    6e-5), where rounding the weights (spacing 3e-5 near 0.05) loses an update of a few steps at lr 1e-5:
    the form in which a run at a small learning rate continues across jobs.

    Each file is written to a temp beside it and renamed into place (``rlwg.files``), the weights
    first: an interrupted export leaves the previous pair, or no pair, never a truncated file.
    """
    name = type(model).__name__
    if name not in ARCHITECTURES or not hasattr(model, "config"):
        raise TypeError(f"save_pretrained exports {sorted(ARCHITECTURES)} models, got {name}")
    stem = Path(path).with_suffix("")
    state = {k: v.detach().to("cpu") for k, v in model.state_dict().items()}
    delta_of = None
    if base is not None:
        reference = load_pretrained(base).state_dict()
        if reference.keys() != state.keys() or any(reference[k].shape != v.shape for k, v in state.items()):
            raise ValueError(f"save_pretrained: base {base} is not the same architecture as the model")
        state = {k: v.float() - reference[k] for k, v in state.items()}
        delta_of = {"name": str(base), "weights_sha256": read_pretrained_config(base).get("weights_sha256")}
    tensors = {k: v.to(dtype).contiguous() for k, v in state.items()}
    config = {"architecture": name, "model_kwargs": model.config, "dtype": str(dtype).removeprefix("torch.")}
    if delta_of is not None:
        config["delta_of"] = delta_of
    config.update(metadata or {})
    json.dumps(config)  # fails here, before any file, if not JSON
    with atomic_file(stem.with_suffix(".safetensors")) as tmp:
        save_file(tensors, str(tmp))
        config["weights_sha256"] = sha256_file(tmp)
    atomic_write_text(stem.with_suffix(".json"), json.dumps(config, indent=2, sort_keys=True) + "\n")
    return stem.with_suffix(".safetensors"), stem.with_suffix(".json")


def read_pretrained_config(name_or_path: str | Path = "sft_default") -> dict:
    """The ``.json`` of a shipped name or an export, checked to describe a world model."""
    config_path = _resolve(name_or_path)[1]
    config = read_json(config_path)
    if config.get("architecture") not in ARCHITECTURES or not isinstance(config.get("model_kwargs"), dict):
        hint = " (3D evaluator weights: rlwg.evaluators.load_pretrained reads them)"
        hint = hint if "config" in config else ""
        raise ValueError(
            f"{config_path} does not describe a world model{hint}: it needs 'architecture' (one of "
            f"{sorted(ARCHITECTURES)}) and 'model_kwargs', as rlwg.models.save_pretrained writes"
        )
    return config


def _add_base(delta: dict, delta_of: dict, config_path: Path) -> dict:
    """The weights ``base + delta`` of an export written with ``save_pretrained(base=...)``, after checking
    that the base is the one it was taken from."""
    base = delta_of.get("name")
    try:
        recorded = read_pretrained_config(base).get("weights_sha256")
    except (FileNotFoundError, ValueError) as err:
        raise ValueError(
            f"{config_path} is a difference from {base!r}, which cannot be read: {err}"
        ) from None
    if recorded != delta_of.get("weights_sha256"):
        raise ValueError(
            f"{config_path} is a difference from {base!r} as it was (weights_sha256 "
            f"{delta_of.get('weights_sha256')}), but {base!r} now has {recorded}: restore that base (git "
            "history) to load it"
        )
    reference = load_pretrained(base).state_dict()
    return {k: v + reference[k].float() for k, v in delta.items()}


def load_pretrained(
    name_or_path: str | Path = "sft_default",
    *,
    device: str | torch.device = "cpu",
    dtype=torch.float32,
    grow: dict | None = None,
    parametrisation: str | None = None,
) -> nn.Module:
    """The world model of a shipped name (``"sft_default"``) or an exported path, in eval mode.

    ``grow`` turns on constructor options that only add zero-initialised modules (``GROWABLE_OPTIONS``,
    e.g. ``{"camera_rays": True}``): the saved weights load into the larger model, which computes the
    same function as the saved one until it is trained.

    ``parametrisation`` other than the saved one (an ActionDiT's ``PARAMETRISATIONS``) changes what the
    network's output means: every saved weight loads, and the output projection restarts at zero, so
    the model starts from that parametrisation's zero-output function (for ``context_x``: copy the
    context frame) on top of the trained trunk. Fine-tuning it is SFT's job.
    """
    weights, config_path = _resolve(name_or_path)
    config = read_pretrained_config(name_or_path)
    grow = dict(grow or {})
    bad = {k: v for k, v in grow.items() if GROWABLE_OPTIONS.get(k, object()) != v}
    if bad:
        raise ValueError(
            f"grow={bad} is not an option that only adds modules; growable options: {GROWABLE_OPTIONS}"
        )
    kwargs = {**config["model_kwargs"], **grow}
    retarget = parametrisation is not None and parametrisation != kwargs.get("parametrisation")
    if retarget:
        if "parametrisation" not in kwargs:
            raise ValueError(
                f"{name_or_path} is a {config['architecture']}, which has no parametrisation to change"
            )
        kwargs["parametrisation"] = parametrisation
    model = ARCHITECTURES[config["architecture"]](**kwargs)
    new = [k for k in grow if config["model_kwargs"].get(k) != grow[k]]
    state = load_safetensors(weights, sha256=config.get("weights_sha256"), recorded_in=config_path)
    state = {k: v.to(torch.float32) for k, v in state.items()}
    if "delta_of" in config:  # a difference from its base (save_pretrained's ``base``): add the base back
        state = _add_base(state, config["delta_of"], config_path)
    state = {k: v.to(dtype) for k, v in state.items()}
    try:
        missing, unexpected = model.load_state_dict(state, strict=not new)
    except RuntimeError as err:  # missing / unexpected keys or shapes: the pair does not belong together
        raise ValueError(f"{weights} does not match the architecture in {config_path}: {err}") from err
    added = {name.split(".", 1)[0] for name in missing}
    if unexpected or not added <= {"ray_embed"}:
        raise ValueError(
            f"{weights} does not match the architecture in {config_path} grown with {grow}: "
            f"missing {sorted(missing)}, unexpected {sorted(unexpected)}"
        )
    if retarget:
        nn.init.zeros_(model.final_layer.linear.weight)
        nn.init.zeros_(model.final_layer.linear.bias)
    return model.to(device=device, dtype=dtype).eval()
