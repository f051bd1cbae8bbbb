"""Plug-in points of the frozen evaluators (paper 3.1, appendix "Evaluators and Rewards").

A 3D evaluator reads a video and returns, for every frame, its pose relative to frame 0, a depth
map and intrinsics; a video evaluator returns sequence-level visual and motion quality in [0, 1].
Both are frozen: they run in eval mode under ``torch.no_grad`` and batch over rollouts. Shapes and
conventions are those of ``docs/conventions.md`` (OpenCV camera axes, ``X_0 = R_t X_t + t_t``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import torch


@dataclass(frozen=True)
class GeometryEstimate:
    """What a 3D evaluator read from a video of ``B`` clips of ``T`` frames.

    ``R``/``t`` are the pose of each frame relative to frame 0 (``R[:, 0] = I``, ``t[:, 0] = 0``),
    ``depth`` is z-depth at the evaluator's resolution ``(H', W')`` (``<= 0``/NaN/inf = invalid),
    ``K`` the intrinsics at that same resolution. ``metric_scale`` is ``None`` when translations are
    already metric, else a per-clip factor the rewards may multiply ``t`` (and depth) by.
    ``valid[b]`` is False where the evaluator could not read clip ``b`` (e.g. pure noise): the rewards
    mark that rollout invalid instead of scoring it.
    """

    R: torch.Tensor  # (B, T, 3, 3)
    t: torch.Tensor  # (B, T, 3)
    depth: torch.Tensor  # (B, T, H', W')
    K: torch.Tensor  # (B, T, 3, 3)
    metric_scale: torch.Tensor | None  # (B,) or None
    valid: torch.Tensor  # (B,) bool

    def __post_init__(self) -> None:
        B, T = self.R.shape[:2]
        checks = {
            "R": (self.R.shape, (B, T, 3, 3)),
            "t": (self.t.shape, (B, T, 3)),
            "K": (self.K.shape, (B, T, 3, 3)),
            "valid": (self.valid.shape, (B,)),
        }
        for name, (got, want) in checks.items():
            if tuple(got) != want:
                raise ValueError(f"GeometryEstimate.{name} has shape {tuple(got)}, expected {want}")
        if self.depth.ndim != 4 or tuple(self.depth.shape[:2]) != (B, T):
            raise ValueError(
                f"GeometryEstimate.depth has shape {tuple(self.depth.shape)}, expected ({B}, {T}, H', W')"
            )
        if self.metric_scale is not None and tuple(self.metric_scale.shape) != (B,):
            raise ValueError(
                f"GeometryEstimate.metric_scale has shape {tuple(self.metric_scale.shape)}, expected ({B},)"
            )
        if self.valid.dtype != torch.bool:
            raise ValueError(f"GeometryEstimate.valid must be a bool tensor, got {self.valid.dtype}")

    def to(self, device: torch.device | str) -> GeometryEstimate:
        scale = None if self.metric_scale is None else self.metric_scale.to(device)
        return GeometryEstimate(
            self.R.to(device),
            self.t.to(device),
            self.depth.to(device),
            self.K.to(device),
            scale,
            self.valid.to(device),
        )


@dataclass(frozen=True)
class VideoScores:
    """Sequence-level visual (``s_vis``) and motion (``s_mot``) quality, each ``(B,)`` in [0, 1]."""

    s_vis: torch.Tensor  # (B,)
    s_mot: torch.Tensor  # (B,)

    def __post_init__(self) -> None:
        if self.s_vis.ndim != 1 or self.s_vis.shape != self.s_mot.shape:
            raise ValueError(
                f"VideoScores needs s_vis and s_mot of one shape (B,), got {tuple(self.s_vis.shape)} "
                f"and {tuple(self.s_mot.shape)}"
            )

    def to(self, device: torch.device | str) -> VideoScores:
        return VideoScores(self.s_vis.to(device), self.s_mot.to(device))


@runtime_checkable
class GeometryEvaluator(Protocol):
    """Reads ``video (B, T, 3, H, W)`` in [0, 1] and returns a :class:`GeometryEstimate`."""

    def __call__(self, video: torch.Tensor) -> GeometryEstimate: ...


@runtime_checkable
class VideoEvaluator(Protocol):
    """Reads ``video (B, T, 3, H, W)`` in [0, 1] and returns :class:`VideoScores`."""

    def __call__(self, video: torch.Tensor) -> VideoScores: ...


def check_video(video: torch.Tensor, who: str) -> None:
    """Raise a clear error unless ``video`` is a ``(B, T, 3, H, W)`` floating tensor."""
    if not isinstance(video, torch.Tensor):
        raise TypeError(f"{who} expects a torch.Tensor video (B, T, 3, H, W), got {type(video).__name__}")
    if video.ndim != 5 or video.shape[2] != 3:
        raise ValueError(f"{who} expects video of shape (B, T, 3, H, W) in [0, 1], got {tuple(video.shape)}")
    if not video.is_floating_point():
        raise ValueError(
            f"{who} expects a floating video in [0, 1], got dtype {video.dtype}; divide uint8 by 255"
        )
