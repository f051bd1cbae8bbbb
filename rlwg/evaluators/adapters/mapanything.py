"""MapAnything (Keetha et al. 2025), the paper's 3D evaluator, behind :class:`GeometryEvaluator`.

``model.infer(views, ...)`` takes one dict per frame (``img (B, 3, H, W)`` normalised for its
DINOv2 encoder, ``data_norm_type``) and returns one dict per frame with, among others,
``camera_poses (B, 4, 4)`` (OpenCV cam-to-world in its world frame), ``depth_z (B, H, W, 1)``,
``intrinsics (B, 3, 3)``, ``mask (B, H, W, 1)`` and ``metric_scaling_factor (B,)`` (already applied:
the outputs are metric). We re-reference the poses to frame 0 and keep ``metric_scale=None``.
``valid`` is False where fewer than ``min_valid_fraction`` of the pixels are inside the model's mask
or any pose or depth is not finite.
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

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def mapanything_to_estimate(predictions: list[dict], min_valid_fraction: float = 0.05) -> GeometryEstimate:
    """Convert ``infer``'s per-view outputs (a list of ``T`` dicts, each batched over ``B``)."""
    if not predictions:
        raise ValueError("MapAnything returned no views")
    for key in ("camera_poses", "depth_z", "intrinsics"):
        if key not in predictions[0]:
            raise KeyError(f"MapAnything output lacks {key!r} (keys: {sorted(predictions[0])})")
    P = torch.stack([p["camera_poses"].float() for p in predictions], 1)  # (B, T, 4, 4)
    R, t = relative_to_first(P[..., :3, :3], P[..., :3, 3])  # (B, T, 3, 3), (B, T, 3)
    depth = torch.stack([p["depth_z"].float().squeeze(-1) for p in predictions], 1)  # (B, T, H, W)
    K = torch.stack([p["intrinsics"].float() for p in predictions], 1)  # (B, T, 3, 3)
    finite = torch.isfinite(P).flatten(1).all(1) & torch.isfinite(depth).flatten(1).all(1)  # (B,)
    if "mask" in predictions[0]:
        mask = torch.stack(
            [p["mask"].reshape(p["mask"].shape[0], -1).float() for p in predictions], 1
        )  # (B, T, HW)
        finite &= mask.mean((1, 2)) >= min_valid_fraction
        depth = torch.where(mask.view_as(depth) > 0, depth, torch.zeros_like(depth))  # masked out = invalid
    return GeometryEstimate(R=R, t=t, depth=depth, K=K, metric_scale=None, valid=finite)


class MapAnythingEvaluator(ModelAdapter):
    """``MapAnything`` from a local checkpoint folder (``from_pretrained(path)``), or a given ``model``.

    ``resolution`` is the ``(H, W)`` the frames are resized to (multiples of its patch size 14);
    depth and ``K`` come back at that resolution.
    """

    def __init__(
        self,
        checkpoint: str | None = None,
        model=None,
        resolution: tuple[int, int] = (252, 252),
        use_amp: bool = True,
        min_valid_fraction: float = 0.05,
    ):
        if model is None:
            if checkpoint is None:
                raise ValueError("MapAnythingEvaluator needs checkpoint= (a local folder) or model=")
            require_file(checkpoint, "MapAnything checkpoint folder")
            models = require(
                "mapanything.models",
                "MapAnything",
                "pip install git+https://github.com/facebookresearch/map-anything",
            )
            model = models.MapAnything.from_pretrained(checkpoint)
        super().__init__(model, resolution)
        self.use_amp, self.min_valid_fraction = use_amp, min_valid_fraction

    @torch.no_grad()
    def __call__(self, video: Tensor) -> GeometryEstimate:
        x = self.frames(video)  # (B, T, 3, h, w)
        mean = x.new_tensor(IMAGENET_MEAN).view(1, 1, 3, 1, 1)
        std = x.new_tensor(IMAGENET_STD).view(1, 1, 3, 1, 1)
        x = (x - mean) / std  # (B, T, 3, h, w) DINOv2 normalisation
        B = x.shape[0]
        views = [{"img": x[:, i], "data_norm_type": ["dinov2"] * B} for i in range(x.shape[1])]
        preds = self.model.infer(views, use_amp=self.use_amp, apply_mask=True, mask_edges=True)
        return mapanything_to_estimate(preds, self.min_valid_fraction)
