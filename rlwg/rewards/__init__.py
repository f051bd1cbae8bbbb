"""Verifiable rewards (paper 3.2), the reward registry, the metrics read from them and the group advantage
(eq. 10)."""

from rlwg.rewards.advantage import AdvantageStats, group_advantages, leave_one_out_advantages
from rlwg.rewards.functional import (
    dtri_pair_ratios,
    dtri_ratio,
    dtri_reward,
    rotation_reward,
    translation_reward,
    translation_scale,
    video_quality_reward,
)
from rlwg.rewards.registry import (
    REWARDS,
    DTRIReward,
    Evaluation,
    FunctionReward,
    GeometryReward,
    Reward,
    RewardSet,
    Rollout,
    RotationReward,
    TranslationReward,
    VideoQualityReward,
    build_rewards,
    commanded_poses,
    register_reward,
)
from rlwg.rewards.scores import METRIC_REWARDS, default_rewards, metric_scores

__all__ = [
    "METRIC_REWARDS",
    "REWARDS",
    "AdvantageStats",
    "DTRIReward",
    "Evaluation",
    "FunctionReward",
    "GeometryReward",
    "Reward",
    "RewardSet",
    "Rollout",
    "RotationReward",
    "TranslationReward",
    "VideoQualityReward",
    "build_rewards",
    "commanded_poses",
    "default_rewards",
    "dtri_pair_ratios",
    "dtri_ratio",
    "dtri_reward",
    "group_advantages",
    "leave_one_out_advantages",
    "metric_scores",
    "register_reward",
    "rotation_reward",
    "translation_reward",
    "translation_scale",
    "video_quality_reward",
]
