"""Pure-noise rollouts read by the shipped evaluators become invalid rollouts for GRPO (no advantage)."""

from types import SimpleNamespace

import torch

from rlwg.data.synthetic import sample_sequence
from rlwg.evaluators import ProxyVideoQuality, load_pretrained
from rlwg.evaluators.corruptions import gaussian_noise
from rlwg.rewards.advantage import group_advantages
from rlwg.rewards.registry import Evaluation, build_rewards


def test_noise_rollouts_get_no_advantage_and_count_as_invalid():
    seq = sample_sequence("seen", "eval", 1)
    context = {k: seq[k][None] for k in ("R", "t", "K", "actions")}  # one context, G = 4 rollouts
    clean = seq["frames"][None].expand(2, -1, -1, -1, -1)
    real = gaussian_noise(clean, torch.tensor([0.0, 0.02]), generator=torch.Generator().manual_seed(0))
    noise = torch.rand(2, *seq["frames"].shape, generator=torch.Generator().manual_seed(1))
    noise[:, 0] = seq["frames"][0]  # collapsed rollouts: the context frame x_0, then pure noise
    video = torch.cat([real, noise])  # (4, 13, 3, 64, 64)
    geometry = load_pretrained()(video)
    assert geometry.valid.tolist() == [True, True, False, False]
    rewards = build_rewards(["trans", "rot", "dtri", "video"])
    scores = rewards(SimpleNamespace(video=video), context, Evaluation(geometry, ProxyVideoQuality()(video)))
    for name in ("trans", "rot", "dtri"):  # geometric rewards of unreadable rollouts are NaN, never a number
        assert torch.isnan(scores[name][2:]).all() and torch.isfinite(scores[name][:2]).all()
    assert (scores["video"][:2] > scores["video"][2:].max()).all()  # the proxy ranks noise lowest too
    advantages, stats = group_advantages(scores, group_size=4)
    assert torch.equal(advantages[2:], torch.zeros(2)) and torch.isfinite(advantages).all()
    assert float(stats.invalid_ratio) == 0.5
