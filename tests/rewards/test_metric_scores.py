"""metric_scores: the paper's T, R, V, DTRI of rollouts, on a case whose answers are known in closed form.

One context, three rollouts (a group), three frames. The command moves the camera sideways by 0.1 m a
frame without turning. Rollout 0 reads the right path shifted by 0.3 m and rolled by 0.1 rad at frames 1
and 2: T = mean(0.09, 0.09) + 0.09, R = 0.1 + 0.1. Rollout 1 reads twice the path with metric scale 1/2:
T = R = 0. Rollout 2 is unreadable. Every depth is 2 m and every relative pose a roll about the optical
axis plus a sideways step, so a reprojected pixel keeps depth 2 m: DTRI = 1.
"""

import math
from types import SimpleNamespace

import pytest
import torch

from rlwg.evaluators import GeometryEstimate, VideoScores
from rlwg.rewards import METRIC_REWARDS, Evaluation, build_rewards, default_rewards, metric_scores

N, T, H, W = 3, 3, 4, 5
nan = float("nan")


def _roll(angle):
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _case():
    actions = torch.zeros(1, T - 1, 6, dtype=torch.float64)
    actions[0, :, 0] = torch.tensor([0.1, 0.2])  # sideways, no rotation
    t_cmd = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]], dtype=torch.float64)
    R = torch.eye(3, dtype=torch.float64).repeat(N, T, 1, 1)  # (N, T, 3, 3)
    R[0, 1:] = _roll(0.1)
    t = t_cmd.repeat(N, 1, 1)  # (N, T, 3)
    t[0, 1:] += torch.tensor([0.0, 0.3, 0.0], dtype=torch.float64)
    t[1] = 2 * t_cmd
    f = (W / 2) / math.tan(math.radians(35.0))
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    geometry = GeometryEstimate(
        R=R,
        t=t,
        depth=torch.full((N, T, H, W), 2.0, dtype=torch.float64),
        K=K.expand(N, T, 3, 3),
        metric_scale=torch.tensor([1.0, 0.5, 1.0], dtype=torch.float64),
        valid=torch.tensor([True, True, False]),
    )
    video = VideoScores(
        s_vis=torch.tensor([0.2, 0.8, 0.5], dtype=torch.float64),
        s_mot=torch.tensor([0.6, 0.4, 0.5], dtype=torch.float64),
    )
    rollout = SimpleNamespace(video=torch.zeros(N, T, 3, H, W))
    return rollout, {"actions": actions}, geometry, video


def _expect(got, want):
    torch.testing.assert_close(got, torch.tensor(want, dtype=torch.float64), equal_nan=True)


def test_known_answers():
    rollout, context, geometry, video = _case()
    scores = metric_scores(rollout, context, Evaluation(geometry, video))
    assert list(scores) == list(METRIC_REWARDS)
    _expect(scores["T"], [0.18, 0.0, nan])
    _expect(scores["R"], [0.2, 0.0, nan])
    _expect(scores["DTRI"], [1.0, 1.0, nan])
    _expect(scores["V"], [0.4, 0.6, 0.5])  # the video reward has no validity: it scores every rollout


def test_the_rewards_options_are_used():
    rollout, context, geometry, video = _case()
    rewards = default_rewards({"trans": {"scale": "none"}})
    scores = metric_scores(rollout, context, Evaluation(geometry, video), rewards)
    _expect(scores["T"][1:2], [0.01 / 2 + 0.04 / 2 + 0.04])  # ignoring the scale: 2 t_cmd against t_cmd


def test_only_what_the_evaluation_holds():
    rollout, context, geometry, video = _case()
    assert list(metric_scores(rollout, context, Evaluation(geometry=geometry))) == ["T", "R", "DTRI"]
    assert list(metric_scores(rollout, context, Evaluation(video=video))) == ["V"]


def test_the_rewards_with_their_sign_turned():
    rollout, context, geometry, video = _case()
    evaluation = Evaluation(geometry, video)
    scores = metric_scores(rollout, context, evaluation)
    r = build_rewards(["trans", "rot", "dtri", "video"])(rollout, context, evaluation)
    for metric, name in METRIC_REWARDS.items():
        sign = -1 if metric in ("T", "R") else 1
        torch.testing.assert_close(scores[metric], sign * r[name], equal_nan=True, rtol=0, atol=0)


def test_a_missing_reward_is_named():
    rollout, context, geometry, video = _case()
    with pytest.raises(KeyError, match="no reward named 'dtri'"):
        metric_scores(rollout, context, Evaluation(geometry, video), build_rewards(["trans", "rot", "video"]))


def test_a_lower_is_better_reward_gives_the_same_metric():
    """A reward stated as its error (``higher_is_better = False``) is oriented once by the reward set and
    once by the metric's ``higher_is_better``: T is the same error as the built-in reward gives."""
    from rlwg.metrics import METRICS
    from rlwg.rewards.registry import FunctionReward, RewardSet

    rollout, context, geometry, video = _case()
    evaluation = Evaluation(geometry, video)
    builtin = build_rewards(["trans", "rot", "dtri", "video"])
    error = FunctionReward("trans", lambda *a: -builtin["trans"](*a), higher_is_better=False)
    rewards = RewardSet([error, *(builtin[n] for n in ("rot", "dtri", "video"))])
    assert METRICS["T"].higher_is_better is False and METRICS["DTRI"].higher_is_better is True
    scores = metric_scores(rollout, context, evaluation, rewards)
    _expect(scores["T"], [0.18, 0.0, nan])
    torch.testing.assert_close(rewards(rollout, context, evaluation)["trans"], -scores["T"], equal_nan=True)
