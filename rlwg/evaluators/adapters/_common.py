"""Shared plumbing of the adapters: lazy imports, local-file checks, pose re-referencing, the wrapped net."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

from rlwg.evaluators.protocols import check_video


def require(module: str, package: str, hint: str, path: str | None = None):
    """Import ``module`` (``path`` put on ``sys.path`` first) or raise an ImportError naming ``package``."""
    if path is not None and path not in sys.path:
        sys.path.insert(0, path)
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(
            f"{module!r} could not be imported: install {package} ({hint}). Original error: {err}"
        ) from err


def require_file(path: str | Path, what: str) -> Path:
    p = Path(path).expanduser()
    if not p.exists():
        raise FileNotFoundError(
            f"{what} not found at {p}: rlwg never downloads weights; put them there or fix the config path"
        )
    return p


def relative_to_first(R_c2w: Tensor, t_c2w: Tensor) -> tuple[Tensor, Tensor]:
    """Camera-to-world poses ``(B, T, 3, 3), (B, T, 3)`` -> poses relative to frame 0, ``T_0t = T_0^-1 T_t``.

    Whatever world frame the model chose (often, not always, its first camera) cancels out.
    """
    R0, t0 = R_c2w[:, :1], t_c2w[:, :1]  # (B, 1, 3, 3), (B, 1, 3)
    R = R0.transpose(-1, -2) @ R_c2w  # (B, T, 3, 3)
    t = (R0.transpose(-1, -2) @ (t_c2w - t0).unsqueeze(-1)).squeeze(-1)  # (B, T, 3)
    return R, t


def resize_video(video: Tensor, size: tuple[int, int]) -> Tensor:
    """``(B, T, 3, H, W)`` -> ``(B, T, 3, *size)`` (bilinear, antialiased when shrinking)."""
    B, T = video.shape[:2]
    if tuple(video.shape[-2:]) == tuple(size):
        return video
    x = F.interpolate(
        video.flatten(0, 1).float(), size=size, mode="bilinear", antialias=True, align_corners=False
    )
    return x.clamp(0, 1).view(B, T, 3, *size)


def no_grad_eval(model) -> None:
    if isinstance(model, torch.nn.Module):
        model.eval().requires_grad_(False)


class ModelAdapter:
    """What the 3D evaluator adapters share: the wrapped network ``model`` moves with :meth:`to`, and
    :meth:`frames` checks a video and resizes it to the network's input ``resolution``."""

    def __init__(self, model, resolution: tuple[int, int]) -> None:
        no_grad_eval(model)
        self.model, self.resolution = model, tuple(resolution)

    def to(self, device):
        self.model.to(device)
        return self

    def frames(self, video: Tensor) -> Tensor:
        """``video (B, T, 3, H, W)`` in [0, 1], checked, resized to ``(B, T, 3, *resolution)``."""
        check_video(video, type(self).__name__)
        return resize_video(video, self.resolution)
