"""The input checks the scores share: a floating tensor; estimate and command of one shape and device."""

from __future__ import annotations

from torch import Tensor


def check_float(x: Tensor, name: str, shape_hint: str) -> None:
    """Raise unless ``x`` is a floating ``torch.Tensor`` (``shape_hint`` says which shape is expected)."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor {shape_hint}, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating tensor {shape_hint}, got dtype {x.dtype}")


def check_trajectories(est: Tensor, cmd: Tensor, tail: tuple[int, ...], what: str) -> None:
    """Raise unless ``{what}_est`` and ``{what}_cmd`` are ``(B, T, *tail)``, ``T >= 1``, on one device."""
    hint = f"(B, T, {', '.join(map(str, tail))})"
    check_float(est, f"{what}_est", hint)
    check_float(cmd, f"{what}_cmd", hint)
    if est.ndim != 2 + len(tail) or tuple(est.shape[2:]) != tail or est.shape[1] == 0:
        raise ValueError(f"{what}_est must have shape {hint} with T >= 1, got {tuple(est.shape)}")
    if est.shape != cmd.shape:
        raise ValueError(f"{what}_est {tuple(est.shape)} and {what}_cmd {tuple(cmd.shape)} differ in shape")
    if est.device != cmd.device:
        raise ValueError(f"{what}_est is on {est.device} but {what}_cmd on {cmd.device}; use one device")
