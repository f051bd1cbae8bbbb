"""Training stages as LightningModules: SFT (``sft.py``), GRPO (``grpo.py``), the tiny evaluator."""

from rlwg.training.common import ADAMW_DEFAULTS, EMA, build_adamw, frozen_copy, load_world_model
from rlwg.training.grpo import GRPOModule as GRPOModule
from rlwg.training.sft import FlowMatchingLoss, SFTModule

__all__ = [
    "ADAMW_DEFAULTS",
    "EMA",
    "FlowMatchingLoss",
    "SFTModule",
    "build_adamw",
    "frozen_copy",
    "load_world_model",
]
