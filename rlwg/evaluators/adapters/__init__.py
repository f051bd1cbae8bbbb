"""Adapters that put the paper's real evaluators behind rlwg's protocols (optional dependencies).

Each adapter imports its package lazily, loads weights from a local path given in the config (no
downloads), and converts the model's own output conventions into docs/conventions.md. The conversions
are pure functions (``*_to_estimate``, ``videoalign_to_scores``) tested on synthetic poses written
in each model's documented convention.
"""

from rlwg.evaluators.adapters.mapanything import MapAnythingEvaluator, mapanything_to_estimate
from rlwg.evaluators.adapters.vggt import VGGTEvaluator, vggt_to_estimate
from rlwg.evaluators.adapters.videoalign import VideoAlignEvaluator, videoalign_to_scores

__all__ = [
    "MapAnythingEvaluator",
    "VGGTEvaluator",
    "VideoAlignEvaluator",
    "mapanything_to_estimate",
    "vggt_to_estimate",
    "videoalign_to_scores",
]
