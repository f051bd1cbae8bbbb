"""Counterfactual action sequences (paper appendix, "Counterfactual Actions").

All functions take absolute actions ``(..., T-1, 6)`` (``(x, y, z, roll, pitch, yaw)`` of frames
1..T-1 w.r.t. frame 0, docs/conventions.md) and return the same shape.
"""

from collections.abc import Callable

import torch
from torch import Tensor

from rlwg.geometry import (
    actions_to_poses,
    compose,
    euler_to_matrix,
    matrix_to_euler,
    poses_to_actions,
    relative_pose,
)

_REFLECT = (-1.0, 1.0, 1.0, -1.0, 1.0, -1.0)  # t -> S t, R -> S R S with S = diag(-1, 1, 1)
_PAPER = (-1.0, 1.0, 1.0, 1.0, -1.0, -1.0)  # the appendix's (-x, y, z, roll, -pitch, -yaw)
MIRROR_MODES = ("reflect", "paper")


def _check(actions: Tensor) -> None:
    if actions.shape[-1] != 6:
        raise ValueError(
            f"actions must have shape (..., 6) = (x, y, z, roll, pitch, yaw), got {tuple(actions.shape)}"
        )


def mirror_actions(actions: Tensor, mode: str = "reflect") -> Tensor:
    """Left-right mirror of a motion.

    ``reflect`` (exact): the world reflected across the camera-0 plane ``x = 0``; rendering the reflected
    scene along it gives the horizontally flipped video. ``paper``: the appendix's linearised formula.
    """
    _check(actions)
    if mode not in MIRROR_MODES:
        raise ValueError(f"unknown mirror mode {mode!r}; choose one of {MIRROR_MODES}")
    sign = torch.tensor(_REFLECT if mode == "reflect" else _PAPER, dtype=actions.dtype, device=actions.device)
    return actions * sign


def reverse_turns(actions: Tensor) -> Tensor:
    """The same motion with every turn the other way.

    Each step's body increment ``T_k^-1 T_{k+1}`` keeps its roll, pitch, forward and vertical parts and
    has its yaw and sideways step negated; the increments are chained again from frame 0. For planar
    motion (no roll or pitch) this equals ``mirror_actions(actions, "reflect")``; applied twice it is
    the identity.
    """
    _check(actions)
    if actions.dim() < 2:
        raise ValueError(f"reverse_turns needs a sequence (..., T-1, 6), got {tuple(actions.shape)}")
    full = torch.cat(
        [torch.zeros_like(actions[..., :1, :]), actions], dim=-2
    )  # (..., T, 6) frame 0 = identity
    R, t = actions_to_poses(full)  # (..., T, 3, 3), (..., T, 3)
    dR, dt = relative_pose(
        R[..., 1:, :, :], t[..., 1:, :], R[..., :-1, :, :], t[..., :-1, :]
    )  # (..., T-1, ...)
    roll, pitch, yaw = matrix_to_euler(dR)  # (..., T-1)
    dR = euler_to_matrix(roll, pitch, -yaw)  # (..., T-1, 3, 3)
    dt = dt * torch.tensor([-1.0, 1.0, 1.0], dtype=dt.dtype, device=dt.device)  # (..., T-1, 3)
    Rk, tk = R[..., 0, :, :], t[..., 0, :]
    poses_R, poses_t = [], []
    for k in range(actions.shape[-2]):  # a chain over the (short) time axis
        Rk, tk = compose(Rk, tk, dR[..., k, :, :], dt[..., k, :])
        poses_R.append(Rk)
        poses_t.append(tk)
    return poses_to_actions(torch.stack(poses_R, dim=-3), torch.stack(poses_t, dim=-2))  # (..., T-1, 6)


COUNTERFACTUALS: dict[str, Callable[[Tensor], Tensor]] = {
    "mirror": lambda a: mirror_actions(a, "reflect"),
    "mirror_paper": lambda a: mirror_actions(a, "paper"),
    "reverse_turns": reverse_turns,
}


def counterfactual_transform(name: str) -> Callable[[Tensor], Tensor]:
    """The transform of :data:`COUNTERFACTUALS` named ``name``; a clear error for any other name."""
    if name not in COUNTERFACTUALS:
        raise ValueError(f"unknown counterfactual {name!r}; choose one of {sorted(COUNTERFACTUALS)}")
    return COUNTERFACTUALS[name]
