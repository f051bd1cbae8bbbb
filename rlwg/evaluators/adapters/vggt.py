"""VGGT (Wang et al. 2025) behind :class:`GeometryEvaluator`.

``VGGT()(images (B, S, 3, H, W) in [0, 1])`` returns ``pose_enc (B, S, 9)`` (translation, quaternion,
field of view), ``depth (B, S, H, W, 1)`` and ``depth_conf (B, S, H, W)``;
``vggt.utils.pose_enc.pose_encoding_to_extri_intri(pose_enc, (H, W))`` turns the encoding into
``extrinsics (B, S, 3, 4)``, camera-from-world OpenCV (``X_cam = E X_world``), and intrinsics. Its
world frame is the first camera, and its scale is normalised, not metric: use the translation
reward's least-squares scale alignment with this evaluator (``metric_scale`` stays ``None``).
``valid`` is False where the median depth confidence is below ``min_confidence`` or any output is
not finite.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rlwg.evaluators.adapters._common import (
    ModelAdapter,
    relative_to_first,
    require,
    require_file,
)
from rlwg.evaluators.protocols import GeometryEstimate

_HINT = "pip install git+https://github.com/facebookresearch/vggt"


def vggt_to_estimate(
    extrinsics: Tensor,
    intrinsics: Tensor,
    depth: Tensor,
    depth_conf: Tensor | None = None,
    min_confidence=1.0,
) -> GeometryEstimate:
    """Camera-from-world extrinsics ``(B, S, 3, 4)``, intrinsics ``(B, S, 3, 3)``, depth ``(B, S, H, W[,1])``.

    Poses come back relative to frame 0, in our ``X_0 = R_t X_t + t_t`` convention.
    """
    E = extrinsics.float()
    R_cw, t_cw = E[..., :3, :3], E[..., :3, 3]  # (B, S, 3, 3), (B, S, 3)
    R_c2w = R_cw.transpose(-1, -2)  # (B, S, 3, 3) inverse rotation
    t_c2w = -(R_c2w @ t_cw.unsqueeze(-1)).squeeze(-1)  # (B, S, 3) camera centres in the world
    R, t = relative_to_first(R_c2w, t_c2w)  # (B, S, 3, 3), (B, S, 3)
    depth = depth.float().squeeze(-1) if depth.ndim == 5 else depth.float()  # (B, S, H, W)
    valid = torch.isfinite(E).flatten(1).all(1) & torch.isfinite(depth).flatten(1).all(1)  # (B,)
    if depth_conf is not None:
        valid &= depth_conf.float().flatten(1).median(1).values >= min_confidence
    return GeometryEstimate(R=R, t=t, depth=depth, K=intrinsics.float(), metric_scale=None, valid=valid)


class VGGTEvaluator(ModelAdapter):
    """VGGT from a local weight file (a ``state_dict`` saved with ``torch.save``), or a given ``model``."""

    def __init__(
        self,
        weights: str | None = None,
        model=None,
        resolution: tuple[int, int] = (252, 252),
        min_confidence: float = 1.0,
        pose_encoding_to_extri_intri=None,
    ):
        if model is None:
            if weights is None:
                raise ValueError("VGGTEvaluator needs weights= (a local .pt state_dict) or model=")
            path = require_file(weights, "VGGT weights")
            model = require("vggt.models.vggt", "vggt", _HINT).VGGT()
            model.load_state_dict(torch.load(path, map_location="cpu"))
        if pose_encoding_to_extri_intri is None:
            pose_encoding_to_extri_intri = require(
                "vggt.utils.pose_enc", "vggt", _HINT
            ).pose_encoding_to_extri_intri
        super().__init__(model, resolution)
        self.min_confidence, self.decode = min_confidence, pose_encoding_to_extri_intri

    @torch.no_grad()
    def __call__(self, video: Tensor) -> GeometryEstimate:
        x = self.frames(video)  # (B, S, 3, h, w)
        out = self.model(x)
        extrinsics, intrinsics = self.decode(out["pose_enc"], x.shape[-2:])  # (B, S, 3, 4), (B, S, 3, 3)
        return vggt_to_estimate(
            extrinsics, intrinsics, out["depth"], out.get("depth_conf"), self.min_confidence
        )
