"""The paper's metrics T, R, V and DTRI of rollouts, computed by the rewards GRPO trains on.

A reward is its metric pointed so that higher is better (section 4.4): ``T = -r_trans`` (m), ``R = -r_rot``
(rad), ``V = r_v`` and ``DTRI = r_dtr``. Two statements decide the signs, each once: a reward's
``higher_is_better`` (``RewardSet.score`` orients it) and a metric's (``rlwg.metrics.METRICS``).
Training's validation, its held-out table and ``rlwg.evaluate`` all score through :func:`metric_scores`,
so a table and a training curve measure the same thing.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor

from rlwg.metrics import METRICS
from rlwg.rewards.registry import Evaluation, RewardSet, Rollout, build_rewards

METRIC_REWARDS = {"T": "trans", "R": "rot", "V": "video", "DTRI": "dtri"}
"""Each metric and the registered reward it is read from."""


def default_rewards(options: Mapping[str, Mapping[str, Any]] | None = None) -> RewardSet:
    """The four rewards of Table 1 with their training defaults; ``options`` maps a name to its kwargs."""
    options = options or {}
    return build_rewards([{"name": n, **dict(options.get(n, {}))} for n in METRIC_REWARDS.values()])


def metric_scores(
    rollout: Rollout,
    context: Mapping[str, Any],
    evaluation: Evaluation,
    rewards: RewardSet | None = None,
) -> dict[str, Tensor]:
    """``{"T", "R", "V", "DTRI"}`` of ``N`` rollouts, ``(N,)`` each, from the rewards named in
    :data:`METRIC_REWARDS` (``rewards``, default :func:`default_rewards`).

    T, R and DTRI come only where ``evaluation.geometry`` is given and V where ``evaluation.video`` is;
    NaN marks a rollout the evaluator could not read. ``rollout``, ``context`` and ``evaluation`` are
    the rewards' own arguments.
    """
    rewards = default_rewards() if rewards is None else rewards
    out = {}
    for metric, name in METRIC_REWARDS.items():
        if (evaluation.video if metric == "V" else evaluation.geometry) is None:
            continue
        r = rewards.score(name, rollout, context, evaluation)  # (N,), higher is better
        out[metric] = r if METRICS[metric].higher_is_better else -r
    return out
