"""Rewards and DTRI on the synthetic renderer's exact depths and poses (the oracle evaluator)."""

import numpy as np
import pytest
import torch
from _references import numpy_dtri_ratio

from rlwg.data.synthetic import sample_sequence
from rlwg.evaluators.oracle import OracleGeometryEvaluator
from rlwg.geometry import consecutive_relative_poses
from rlwg.metrics import DTRI
from rlwg.rewards import Evaluation, build_rewards, dtri_pair_ratios, group_advantages

H, W, T, G = 32, 32, 6, 2


@pytest.fixture(scope="module")
def batch():
    samples = [
        sample_sequence(regime, "val", 3, height=H, width=W, num_frames=T)
        for regime in ("seen", "counterfactual")
    ]
    return {k: torch.stack([s[k] for s in samples]) for k in ("frames", "depth", "R", "t", "K", "actions")}


@pytest.fixture(scope="module")
def scores(batch):
    video = batch["frames"].repeat_interleave(G, 0)  # (B*G, T, 3, H, W): G rollouts per context
    geometry = OracleGeometryEvaluator().bind(batch)(video)
    rollout = type("Rollout", (), {"video": video})()
    return build_rewards(["trans", "rot", "dtri"])(rollout, batch, Evaluation(geometry))


def test_oracle_pose_rewards_vanish_in_every_regime(scores):
    torch.testing.assert_close(scores["trans"], torch.zeros(2 * G), atol=1e-5, rtol=0)
    torch.testing.assert_close(scores["rot"], torch.zeros(2 * G), atol=2e-3, rtol=0)


def test_oracle_dtri_matches_the_per_pixel_reference(batch, scores):
    depth = batch["depth"].double()
    R_rel, t_rel = consecutive_relative_poses(batch["R"].double(), batch["t"].double())
    K = batch["K"].double()
    ratios = dtri_pair_ratios(depth, R_rel, t_rel, K)  # (B, T-1)
    ref = np.array(
        [
            [
                numpy_dtri_ratio(
                    depth[b, p].numpy(),
                    depth[b, p + 1].numpy(),
                    R_rel[b, p].numpy(),
                    t_rel[b, p].numpy(),
                    K[b].numpy(),
                    K[b].numpy(),
                )  # fmt: skip
                for p in range(T - 1)
            ]
            for b in range(2)
        ]
    )
    np.testing.assert_allclose(ratios.numpy(), ref, rtol=1e-12)
    # The float32 reward of the oracle agrees with the float64 reference to a few pixels per pair.
    np.testing.assert_allclose(
        scores["dtri"].reshape(2, G).numpy(), ref.mean(1)[:, None].repeat(G, 1), atol=5e-3
    )
    # The metric over the same pairs, per pair, is the reward.
    metric = DTRI(per_pair=True)
    B, P = R_rel.shape[:2]
    K_pairs = K.repeat_interleave(P, 0)  # (B*P, 3, 3)
    metric.update(
        depth[:, :-1].reshape(B * P, H, W), depth[:, 1:].reshape(B * P, H, W),
        R_rel.reshape(B * P, 3, 3), t_rel.reshape(B * P, 3), K_pairs, K_pairs,
    )  # fmt: skip
    assert metric.compute().item() == pytest.approx(ref.mean(), rel=1e-6)


def test_true_motion_scores_above_no_motion_and_reversed_motion(batch):
    depth, K = batch["depth"], batch["K"]
    R_rel, t_rel = consecutive_relative_poses(batch["R"], batch["t"])
    true = dtri_pair_ratios(depth, R_rel, t_rel, K).mean(1)  # (B,)
    still = dtri_pair_ratios(depth, torch.eye(3).expand_as(R_rel), torch.zeros_like(t_rel), K).mean(1)
    R_back = R_rel.transpose(-1, -2)
    back = dtri_pair_ratios(depth, R_back, -(R_back @ t_rel[..., None])[..., 0], K).mean(1)
    assert (true > 0.6).all()
    assert (true > still).all() and (still > back).all()


def test_identical_oracle_rollouts_give_zero_advantage(scores):
    # Every rollout of a group read exactly the truth: no rollout is better, so nothing is learned.
    adv, stats = group_advantages(scores, G)
    assert torch.equal(adv, torch.zeros(2 * G))
    assert stats.zero_std_ratio.item() == 1.0 and stats.invalid_ratio.item() == 0.0
