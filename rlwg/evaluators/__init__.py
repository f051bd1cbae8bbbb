"""Frozen evaluators: 3D geometry (poses, depth, intrinsics) and video quality (paper 3.1)."""

from rlwg.evaluators.offload import Offloadable
from rlwg.evaluators.oracle import OracleGeometryEvaluator
from rlwg.evaluators.protocols import GeometryEstimate, GeometryEvaluator, VideoEvaluator, VideoScores
from rlwg.evaluators.proxy_video import ProxyVideoQuality
from rlwg.evaluators.tiny_geometry import TinyGeometryNet, load_pretrained

__all__ = [
    "GeometryEstimate",
    "GeometryEvaluator",
    "Offloadable",
    "OracleGeometryEvaluator",
    "ProxyVideoQuality",
    "TinyGeometryNet",
    "VideoEvaluator",
    "VideoScores",
    "load_pretrained",
]
