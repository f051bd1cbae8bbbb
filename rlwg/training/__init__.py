"""Training stages as LightningModules: SFT (``sft.py``), GRPO (``grpo.py``), the tiny evaluator
(``evaluator.py``).

The names below are imported lazily (PEP 562), so that importing one of these modules (``common``,
say) does not load the others.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "AdamWOptions": "rlwg.training.options",
    "LRScheduleOptions": "rlwg.training.options",
    "EMA": "rlwg.training.common",
    "LRSchedule": "rlwg.training.common",
    "build_adamw": "rlwg.training.common",
    "frozen_copy": "rlwg.training.common",
    "load_world_model": "rlwg.models.loading",
    "FlowMatchingLoss": "rlwg.training.sft",
    "ValidationOptions": "rlwg.training.sft",
    "SFTModule": "rlwg.training.sft",
    "GRPOModule": "rlwg.training.grpo",
    "EvaluatorModule": "rlwg.training.evaluator",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'rlwg.training' has no attribute {name!r}")
    value = getattr(importlib.import_module(_WHERE[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
