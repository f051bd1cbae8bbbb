"""The paper's three evaluation regimes (section 4.3) as indexable sources of evaluation sequences.

An *evaluation sequence* is the sequence dict of ``docs/ARCHITECTURE.md`` whose ``actions`` are the
command the world model gets, ``R``/``t`` the poses of that command (frame 0 = identity), plus
``has_truth``: whether ``frames``/``depth`` are the true render of exactly that command. In the synthetic
world they always are: a counterfactual sequence is re-rendered from the same scene along the
counterfactual poses, which is what the camera would really have seen after ``x_0``. For a real
dataset only the recorded command has a true video; its counterfactual sequences keep the recorded
frames (frame 0 is still the context) with ``has_truth = False``, and get no PSNR, SSIM or oracle row.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch

from rlwg.geometry import actions_to_poses

REGIMES = ("seen", "counterfactual", "unseen")

# (sequence, R (T, 3, 3), t (T, 3)) -> (rgb (T, 3, H, W), depth (T, H, W)): the true render of new poses
Renderer = Callable[[dict[str, Any], torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def command_poses(actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Poses of every frame of one sequence's ``actions (T-1, 6)``, frame 0 the identity: ``R (T, 3, 3)``,
    ``t (T, 3)``.

    The poses an evaluation sequence carries. ``rlwg.rewards.commanded_poses`` is the rewards' reading
    of a batch: frames 1..T-1 only, per rollout, from ``actions`` or else from stored ``R``/``t``.
    """
    R, t = actions_to_poses(actions)  # (T-1, 3, 3), (T-1, 3)
    eye = torch.eye(3, dtype=R.dtype, device=R.device)[None]  # (1, 3, 3)
    zero = torch.zeros(1, 3, dtype=t.dtype, device=t.device)  # (1, 3)
    return torch.cat([eye, R]), torch.cat([zero, t])  # (T, 3, 3), (T, 3)


class RegimeSource:
    """``base[i]`` sequences of one regime, optionally under a counterfactual transform of the actions.

    ``renderer`` gives the true render of the transformed poses (synthetic world); without one the
    transformed sequences carry ``has_truth = False``.
    """

    def __init__(
        self,
        regime: str,
        base: Sequence[dict[str, Any]],
        *,
        transform: Callable[[torch.Tensor], torch.Tensor] | None = None,
        renderer: Renderer | None = None,
    ) -> None:
        if regime not in REGIMES:
            raise ValueError(f"unknown regime {regime!r}; choose from {REGIMES}")
        self.regime, self.base, self.transform, self.renderer = regime, base, transform, renderer

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> dict[str, Any]:
        seq = dict(self.base[index])
        missing = [k for k in ("frames", "actions", "K") if k not in seq]
        if missing:
            raise KeyError(
                f"{self.regime} sequence {index} lacks {missing}; see the sequence dict of ARCHITECTURE.md"
            )
        seq["index"] = index
        seq.setdefault("has_truth", True)
        if self.transform is None:
            if "R" not in seq or "t" not in seq:
                seq["R"], seq["t"] = command_poses(seq["actions"])
            return seq
        actions = self.transform(seq["actions"])  # (T-1, 6)
        R, t = command_poses(actions)  # (T, 3, 3), (T, 3)
        seq.update(actions=actions, R=R, t=t, regime=self.regime)
        if self.renderer is None:
            seq["has_truth"] = False
            return seq
        frames, depth = self.renderer(seq, R, t)  # (T, 3, H, W), (T, H, W)
        if frames.shape != seq["frames"].shape:
            raise ValueError(
                f"the renderer returned frames {tuple(frames.shape)}, "
                f"the sequence has {tuple(seq['frames'].shape)}"
            )
        # the counterfactual keeps the context: the re-render's frame 0 is the original x_0
        frames = torch.cat([seq["frames"][:1], frames[1:].to(seq["frames"])])
        seq.update(frames=frames, depth=depth.to(seq["frames"].dtype), has_truth=True)
        return seq
