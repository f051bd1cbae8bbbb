"""Frozen evaluators: 3D geometry (poses, depth, intrinsics) and video quality (paper 3.1)."""

from rlwg.evaluators.protocols import GeometryEstimate, GeometryEvaluator, VideoEvaluator, VideoScores

__all__ = ["GeometryEstimate", "GeometryEvaluator", "VideoEvaluator", "VideoScores"]
