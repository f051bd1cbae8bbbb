"""The multi-objective group-relative advantage of GRPO (paper eq. 10, docs/conventions.md "Group advantage").

Rollouts are laid out contiguously by group: rollouts ``g * G .. g * G + G - 1`` share context ``g``.
Each reward is z-scored inside its group, the z-scores are summed with weights, and the sum is
z-scored again. A rollout with any NaN or inf reward is invalid: it gets advantage 0 and enters no
mean or std, so one failed evaluation does not shift the baseline of the rest of its group.

That exclusion makes an unreadable rollout exactly as good as its group's average: nothing pushes the
policy away from videos the evaluator cannot read, and a policy drifting there looks better on the
readable rest. ``unreadable_weight > 0`` (off by default, a deliberate departure from docs/conventions.md
for groups that mix readable and unreadable rollouts) adds readability as one more reward term
``u = 1[valid]``, z-scored over the whole group with that weight; an invalid rollout's other terms
score 0 (its group's readable mean) and the combined score is z-scored over the whole group, so
invalid rollouts get a (negative) advantage too. Groups that are all readable get eq. 10 unchanged,
groups that are all unreadable get advantage 0.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

STD_EPS = 1e-8

# what a GRPO update trains on: the group advantages of eq. 10, a null control, or minus eq. 10
ADVANTAGE_SOURCES = ("group", "random", "negated")
ADVANTAGE_BASELINES = ("group", "leave_one_out")


@dataclass(frozen=True)
class AdvantageStats:
    """What GRPO logs about one batch of rewards (all scalars are 0-dim float tensors).

    ``reward_mean`` / ``reward_std`` are each reward's mean and population std over the valid rollouts
    of the whole batch; ``group_std`` is each reward's within-group std averaged over groups with at
    least one valid rollout (the spread eq. 10 actually normalises by). ``zero_std_ratio`` is the
    fraction of groups whose combined score has std below ``STD_EPS`` (every advantage of such a group
    is 0, so it teaches nothing), ``reward_zero_std_ratio`` the same per reward, and ``invalid_ratio``
    the fraction of rollouts with a NaN or inf reward.
    """

    reward_mean: dict[str, Tensor]
    reward_std: dict[str, Tensor]
    group_std: dict[str, Tensor]
    reward_zero_std_ratio: dict[str, Tensor]
    zero_std_ratio: Tensor
    invalid_ratio: Tensor

    def as_dict(self, prefix: str = "") -> dict[str, Tensor]:
        """Flat ``{name: scalar}`` for ``LightningModule.log_dict``, e.g. ``"reward/trans/mean"``."""
        out = {f"{prefix}zero_std_ratio": self.zero_std_ratio, f"{prefix}invalid_ratio": self.invalid_ratio}
        for name in self.reward_mean:
            out[f"{prefix}reward/{name}/mean"] = self.reward_mean[name]
            out[f"{prefix}reward/{name}/std"] = self.reward_std[name]
            out[f"{prefix}reward/{name}/group_std"] = self.group_std[name]
            out[f"{prefix}reward/{name}/zero_std_ratio"] = self.reward_zero_std_ratio[name]
        return out


def _as_matrix(rewards: Tensor | Mapping[str, Tensor]) -> tuple[Tensor, list[str]]:
    if isinstance(rewards, Mapping):
        if not rewards:
            raise ValueError("group_advantages needs at least one reward, got an empty dict")
        names = list(rewards)
        columns = [torch.as_tensor(rewards[n]) for n in names]
        for name, col in zip(names, columns):
            if col.ndim != 1:
                raise ValueError(f"reward {name!r} must have shape (N,), got {tuple(col.shape)}")
            _check_real(col, f"reward {name!r}")
        devices = {n: str(c.device) for n, c in zip(names, columns)}
        if len(set(devices.values())) > 1:
            raise ValueError(
                f"every reward must be on one device, got {devices}; move them with .to(...) (a reward "
                "computed on the CPU beside GPU rewards, say)"
            )
        if len({col.shape[0] for col in columns}) != 1:
            sizes = {n: c.shape[0] for n, c in zip(names, columns)}
            raise ValueError(f"every reward must score the same N rollouts, got sizes {sizes}")
        return torch.stack(columns, dim=-1), names  # (N, K)
    if not isinstance(rewards, Tensor):
        raise TypeError(
            f"rewards must be an (N, K) tensor or a dict of (N,) tensors, got {type(rewards).__name__}"
        )
    if rewards.ndim != 2 or rewards.shape[1] == 0:
        raise ValueError(f"rewards must have shape (N, K) with K >= 1, got {tuple(rewards.shape)}")
    _check_real(rewards, "rewards")
    return rewards, [f"r{k}" for k in range(rewards.shape[1])]


def _check_real(x: Tensor, name: str) -> None:
    """A reward is a real number: a complex one would enter the means as its real part alone."""
    if x.is_complex():
        raise ValueError(f"{name} must hold real numbers, got dtype {x.dtype}; a reward is a real score")


def _as_weights(weights: Sequence[float] | Mapping[str, float] | None, names: list[str]) -> Tensor:
    if weights is None:
        return torch.ones(len(names), dtype=torch.float64)
    if isinstance(weights, Mapping):
        unknown = set(weights) - set(names)
        if unknown:
            raise ValueError(f"weights name rewards {sorted(unknown)} that are not among the rewards {names}")
        w = torch.tensor([float(weights.get(n, 1.0)) for n in names], dtype=torch.float64)
    else:
        w = torch.as_tensor(weights, dtype=torch.float64).flatten()
        if w.numel() != len(names):
            raise ValueError(f"got {w.numel()} weights for {len(names)} rewards {names}")
    if not torch.isfinite(w).all():
        raise ValueError(f"weights must be finite, got {w.tolist()}")
    return w


def _masked_mean_std(x: Tensor, mask: Tensor, count: Tensor) -> tuple[Tensor, Tensor]:
    """Mean and population std of ``x`` over ``mask`` along dim 1; 0 where nothing is counted."""
    xm = torch.where(mask, x, torch.zeros_like(x))
    denom = count.clamp_min(1)
    mean = xm.sum(dim=1, keepdim=True) / denom  # (groups, 1, ...)
    dev = torch.where(mask, x - mean, torch.zeros_like(x))
    std = (dev.square().sum(dim=1, keepdim=True) / denom).sqrt()  # (groups, 1, ...)
    return mean, std


def _batch_stats(
    r: Tensor, valid: Tensor, std_k: Tensor, live_s: Tensor, names: list[str], dtype: torch.dtype
) -> AdvantageStats:
    """Stats of rewards ``r (groups, G, K)`` with ``valid (groups, G)``, group stds ``std_k (groups, K)``
    and ``live_s (groups,)`` (the combined score varies)."""
    groups, G, K = r.shape
    flat_valid = valid.reshape(1, groups * G, 1)  # (1, N, 1)
    all_mean, all_std = _masked_mean_std(
        r.reshape(1, groups * G, K), flat_valid.expand(1, groups * G, K), flat_valid.sum(dim=1, keepdim=True)
    )  # (1, 1, K)
    nonempty = valid.any(dim=1)  # (groups,)
    group_std = (std_k * nonempty.unsqueeze(-1)).sum(dim=0) / nonempty.sum().clamp_min(1)  # (K,)
    dead_k = (std_k < STD_EPS).to(torch.float64).mean(dim=0)  # (K,)
    per_reward = lambda x: {n: x[k].to(dtype) for k, n in enumerate(names)}
    return AdvantageStats(
        reward_mean=per_reward(all_mean[0, 0]),
        reward_std=per_reward(all_std[0, 0]),
        group_std=per_reward(group_std),
        reward_zero_std_ratio=per_reward(dead_k),
        zero_std_ratio=(~live_s).to(dtype).mean(),
        invalid_ratio=(~valid).to(dtype).mean(),
    )


def group_advantages(
    rewards: Tensor | Mapping[str, Tensor],
    group_size: int,
    weights: Sequence[float] | Mapping[str, float] | None = None,
    unreadable_weight: float = 0.0,
) -> tuple[Tensor, AdvantageStats]:
    """Advantages ``A (N,)`` of ``N = groups * group_size`` rollouts from ``K`` rewards (eq. 10).

    ``rewards`` is an ``(N, K)`` tensor (names ``r0..r{K-1}`` in the stats) or a dict ``name -> (N,)``;
    every reward must be higher-is-better. ``weights`` (default all 1) is a sequence of ``K`` numbers or
    a dict ``name -> weight`` (missing names weigh 1). Computed in float64, returned in the rewards'
    floating dtype (float32 for integer rewards). ``unreadable_weight`` (default 0: docs/conventions.md's
    exclusion) weighs the readability term of the module docstring; with it, invalid rollouts of mixed
    groups get advantages too.
    """
    if not (isinstance(unreadable_weight, (int, float)) and math.isfinite(unreadable_weight)) or (
        unreadable_weight < 0
    ):
        raise ValueError(f"unreadable_weight must be a finite number >= 0, got {unreadable_weight!r}")
    r, names = _as_matrix(rewards)  # (N, K)
    if isinstance(group_size, bool) or not isinstance(group_size, int) or group_size < 1:
        raise ValueError(f"group_size must be a positive int, got {group_size!r}")
    N, K = r.shape
    if N == 0 or N % group_size != 0:
        raise ValueError(
            f"got N = {N} rollouts, which is not a positive multiple of group_size = {group_size}; "
            "lay rollouts out contiguously as groups x group_size"
        )
    out_dtype = r.dtype if r.is_floating_point() else torch.float32
    w = _as_weights(weights, names).to(r.device)  # (K,)
    G = group_size
    r = r.detach().to(torch.float64).reshape(N // G, G, K)  # (groups, G, K)

    valid = torch.isfinite(r).all(dim=-1)  # (groups, G)
    count = valid.sum(dim=1, keepdim=True)  # (groups, 1)
    valid_k = valid.unsqueeze(-1).expand_as(r)  # (groups, G, K)
    mean_k, std_k = _masked_mean_std(r, valid_k, count.unsqueeze(-1))  # (groups, 1, K)
    live_k = std_k >= STD_EPS  # (groups, 1, K)
    z = torch.where(valid_k & live_k, (r - mean_k) / std_k.clamp_min(STD_EPS), torch.zeros_like(r))  # eq. 10
    s = (z * w).sum(dim=-1)  # (groups, G)
    scored = valid  # (groups, G) the rollouts that get an advantage
    if unreadable_weight > 0:
        u = valid.to(torch.float64)  # (groups, G) readability, 1 = the evaluator could read it
        mean_u, std_u = u.mean(dim=1, keepdim=True), u.std(dim=1, correction=0, keepdim=True)  # (groups, 1)
        z_u = torch.where(std_u >= STD_EPS, (u - mean_u) / std_u.clamp_min(STD_EPS), torch.zeros_like(u))
        s = s + unreadable_weight * z_u  # (groups, G)
        scored = torch.ones_like(valid)
    mean_s, std_s = _masked_mean_std(s, scored, scored.sum(dim=1, keepdim=True))  # (groups, 1)
    live_s = std_s >= STD_EPS  # (groups, 1)
    adv = torch.where(scored & live_s, (s - mean_s) / std_s.clamp_min(STD_EPS), torch.zeros_like(s))  # eq. 10

    stats = _batch_stats(r, valid, std_k.squeeze(1), live_s.squeeze(1), names, out_dtype)
    return adv.reshape(N).to(out_dtype), stats


def trained_rollouts(
    scores: Mapping[str, Tensor], video: Tensor, unreadable_weight: float = 0.0
) -> tuple[Tensor, Tensor]:
    """``valid (N,)``: every reward of the rollout finite; ``trained (N,)``: the rollouts whose steps enter
    the update, the valid ones, and with ``unreadable_weight > 0`` (they carry an advantage too) also the
    unreadable ones whose ``video (N, T, 3, H, W)`` is finite."""
    valid = torch.stack([torch.isfinite(r) for r in scores.values()], dim=-1).all(dim=-1)  # (N,)
    trained = valid
    if unreadable_weight > 0:
        trained = valid | torch.isfinite(video).flatten(1).all(dim=1).to(valid.device)
    return valid, trained


def null_control_advantages(trained: Tensor, group_size: int, seed: int) -> Tensor:
    """Null-control advantages ``(N,)``: per group, standard normals (float64, drawn on the CPU from
    ``seed``) z-scored over its ``trained (N,)`` rollouts, i.e. eq. 10 applied to a reward that is pure
    noise; 0 for the others. Returned as float32 on ``trained``'s device."""
    gen = torch.Generator().manual_seed(seed)
    noise = torch.randn(trained.shape[0], generator=gen, dtype=torch.float64)  # (N,)
    noise = torch.where(trained.cpu(), noise, torch.full_like(noise, float("nan")))  # (N,)
    advantages, _ = group_advantages({"noise": noise}, group_size)  # (N,)
    return advantages.to(torch.float32).to(trained.device)


def source_advantages(source: str, advantages: Tensor, trained: Tensor, group_size: int, seed: int) -> Tensor:
    """The advantages ``(N,)`` an update trains on under ``source`` (:data:`ADVANTAGE_SOURCES`): the group
    ``advantages`` of eq. 10 as they are (``"group"``), :func:`null_control_advantages` of ``trained``
    from ``seed`` (``"random"``), or minus the group advantages (``"negated"``, a sign test)."""
    if source == "group":
        return advantages
    if source == "random":
        return null_control_advantages(trained, group_size, seed)
    if source == "negated":
        return -advantages
    raise ValueError(f"advantage source must be one of {ADVANTAGE_SOURCES}, got {source!r}")


def leave_one_out_advantages(
    rewards: Tensor | Mapping[str, Tensor],
    group_size: int,
    weights: Sequence[float] | Mapping[str, float] | None = None,
) -> Tensor:
    """Leave-one-out (RLOO) advantages ``A (N,)`` with a batch-level score for unreadable rollouts.

    Each reward is standardised over the readable rollouts of the whole batch (so the rewards add on one
    scale without a per-group std, which eq. 10 divides by), ``s = sum_k w_k z_k``, and
    ``A_i = s_i - mean_{j != i} s_j`` over the other rollouts of ``i``'s group. An unreadable rollout (any
    NaN or inf reward) scores the batch's lowest readable ``s``, so becoming unreadable is never better
    than the worst readable rollout; in a group with no readable rollout every rollout gets that floor
    minus the batch's readable mean (negative) instead of eq. 10's 0. Float64 inside, returned in the
    rewards' floating dtype; all 0 when nothing in the batch is readable.
    """
    r, names = _as_matrix(rewards)  # (N, K)
    if isinstance(group_size, bool) or not isinstance(group_size, int) or group_size < 2:
        raise ValueError(f"group_size must be an int >= 2 (a leave-one-out baseline), got {group_size!r}")
    N, K = r.shape
    if N % group_size != 0:
        raise ValueError(f"got N = {N} rollouts, which is not a multiple of group_size = {group_size}")
    out_dtype = r.dtype if r.is_floating_point() else torch.float32
    w = _as_weights(weights, names).to(r.device)  # (K,)
    r = r.detach().to(torch.float64)
    valid = torch.isfinite(r).all(dim=-1)  # (N,)
    if not valid.any():
        return torch.zeros(N, dtype=out_dtype, device=r.device)
    rv = r[valid]  # (N_valid, K)
    mean, std = rv.mean(dim=0), rv.std(dim=0, correction=0)  # (K,)
    z = torch.where(std >= STD_EPS, (r - mean) / std.clamp_min(STD_EPS), torch.zeros_like(r))  # (N, K)
    s = (z * w).sum(dim=-1)  # (N,)
    s = torch.where(valid, s, s[valid].min())  # (N,) the batch-level floor for unreadable rollouts
    G = group_size
    sg = s.reshape(N // G, G)  # (groups, G)
    adv = sg - (sg.sum(dim=1, keepdim=True) - sg) / (G - 1)  # (groups, G) s_i - mean of the others
    dead = ~valid.reshape(N // G, G).any(dim=1, keepdim=True)  # (groups, 1) no readable rollout
    adv = torch.where(dead, s[valid].min() - s[valid].mean(), adv)  # (groups, G)
    return adv.reshape(N).to(out_dtype)


def batch_advantages(
    scores: Mapping[str, Tensor],
    video: Tensor,
    group_size: int,
    weights: Mapping[str, float] | None = None,
    baseline: str = "group",
    unreadable_weight: float = 0.0,
) -> tuple[Tensor, AdvantageStats, Tensor, Tensor]:
    """``(advantages (N,), stats, valid (N,), trained (N,))`` of one batch of rollouts under ``baseline``
    (:data:`ADVANTAGE_BASELINES`): ``"group"``, eq. 10 (:func:`group_advantages`, with
    ``unreadable_weight``) on the rollouts :func:`trained_rollouts` picks; ``"leave_one_out"``,
    :func:`leave_one_out_advantages` on every rollout whose ``video (N, T, 3, H, W)`` is finite (an
    unreadable one scores the batch's floor, so ``unreadable_weight`` must be 0). ``stats`` are eq. 10's
    either way (what is logged)."""
    if baseline not in ADVANTAGE_BASELINES:
        raise ValueError(f"baseline must be one of {ADVANTAGE_BASELINES}, got {baseline!r}")
    advantages, stats = group_advantages(scores, group_size, weights, unreadable_weight=unreadable_weight)
    valid, trained = trained_rollouts(scores, video, unreadable_weight)
    if baseline == "leave_one_out":
        if unreadable_weight > 0:
            raise ValueError(
                "the leave_one_out baseline scores unreadable rollouts itself: unreadable_weight 0"
            )
        advantages = leave_one_out_advantages(scores, group_size, weights).to(advantages.dtype)
        trained = torch.isfinite(video).flatten(1).all(dim=1).to(valid.device)
    return advantages, stats, valid, trained
