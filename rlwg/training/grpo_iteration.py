"""What one GRPO iteration produced (``GRPOModule.grpo_iteration``), and what of it is logged and shown."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import torch

from rlwg.diffusion import Trajectory
from rlwg.rewards.advantage import AdvantageStats
from rlwg.rewards.registry import Evaluation, RewardSet

__all__ = ["IterationResult", "PhaseTimer"]


@dataclass
class IterationResult:
    """One GRPO iteration's rollouts, readings, rewards, advantages and update diagnostics."""

    traj: Trajectory  # the rollouts, N = B * G
    evaluation: Evaluation  # the frozen evaluators' reading
    scores: dict[str, torch.Tensor]  # reward name -> (N,)
    advantages: torch.Tensor  # (N,) the advantages trained on
    valid: torch.Tensor  # (N,) every reward finite
    trained: torch.Tensor  # (N,) the rollouts whose steps entered the loss
    stats: AdvantageStats  # the group-advantage statistics (rlwg.rewards.advantage)
    diag: dict[str, float]  # the update's diagnostics (rlwg.training.grpo_loss.UPDATE_DIAGNOSTICS)
    grad_norm: torch.Tensor  # the gradient norm before clipping
    phases: dict[str, float]  # wall seconds of sample, evaluate, rewards, update

    def metrics(self, rewards: RewardSet) -> dict[str, torch.Tensor]:
        """The logged scalars: the advantage statistics, the update's diagnostics, the mean summed reward
        ``sum_k w_k r_k`` of the valid rollouts (NaN if none), the mean, std and largest ``|A|`` of the
        advantages trained on, the gradient norm and each phase's seconds (``"sec/<phase>"``)."""
        summed = rewards.weighted_sum(self.scores)[self.valid]  # (N_valid,)
        logs = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in self.stats.as_dict().items()}
        logs.update({k: torch.tensor(v, dtype=torch.float32) for k, v in self.diag.items()})
        logs["reward/sum/mean"] = summed.float().mean() if summed.numel() else torch.tensor(float("nan"))
        adv = self.advantages[self.trained].float()  # (N_trained,)
        logs["adv/mean"] = adv.mean() if adv.numel() else torch.tensor(0.0)
        logs["adv/std"] = adv.std(correction=0) if adv.numel() else torch.tensor(0.0)
        logs["adv/abs_max"] = self.advantages.abs().max().float()
        logs["grad_norm"] = self.grad_norm.cpu()
        logs.update({f"sec/{name}": torch.tensor(sec) for name, sec in self.phases.items()})
        return logs

    def first_group(self, group_size: int) -> dict[str, Any]:
        """The first context's ``group_size`` rollouts on the CPU (video, actions, rewards, advantages,
        the evaluated translations), as ``RolloutStrip`` shows them."""
        G, geometry = group_size, self.evaluation.geometry
        return {
            "video": self.traj.video[:G].detach().cpu(),
            "actions": self.traj.actions[:G].detach().cpu(),
            "rewards": {name: r[:G].detach().cpu() for name, r in self.scores.items()},
            "advantages": self.advantages[:G].detach().cpu(),
            "evaluated_t": geometry.t[:G].detach().cpu() if geometry is not None else None,
        }


class PhaseTimer:
    """``timer(name)`` records the wall seconds since the previous call (or construction) as phase ``name``
    in ``phases``, after draining a CUDA ``device``, so the time is that phase's."""

    def __init__(self, device: torch.device) -> None:
        self.device, self.phases, self._mark = device, {}, time.perf_counter()

    def __call__(self, name: str) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        now = time.perf_counter()
        self.phases[name] = now - self._mark
        self._mark = now
