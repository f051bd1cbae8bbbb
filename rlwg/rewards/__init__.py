"""Verifiable rewards (paper 3.2), the reward registry and the group advantage (eq. 9)."""

from rlwg.rewards.advantage import AdvantageStats, group_advantages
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

__all__ = [
    "REWARDS",
    "AdvantageStats",
    "DTRIReward",
    "Evaluation",
    "FunctionReward",
    "Reward",
    "RewardSet",
    "Rollout",
    "RotationReward",
    "TranslationReward",
    "VideoQualityReward",
    "build_rewards",
    "commanded_poses",
    "dtri_pair_ratios",
    "dtri_ratio",
    "dtri_reward",
    "group_advantages",
    "register_reward",
    "rotation_reward",
    "translation_reward",
    "translation_scale",
    "video_quality_reward",
]
