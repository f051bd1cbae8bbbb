"""The oracle 3D evaluator of the synthetic world: exact poses, depth and intrinsics.

The synthetic renderer knows the true geometry of every clip, so this evaluator reads nothing from
the pixels: it returns the geometry it was given. It is the floor of "the evaluator's own error" in
tests and benchmarks (rewards computed with it measure the world model alone).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from rlwg.evaluators.protocols import GeometryEstimate, check_video


class OracleGeometryEvaluator:
    """Returns the bound ground truth for any video of matching batch size.

    Give it the truth either at construction (``R (B, T, 3, 3)``, ``t (B, T, 3)``, ``depth (B, T, H, W)``,
    ``K (B, 3, 3)`` or ``(B, T, 3, 3)``) or with :meth:`bind` on a sequence batch dict (keys ``R``, ``t``,
    ``depth``, ``K``, as yielded by ``rlwg.data.synthetic``), before each call. A video of ``B * G``
    clips (``G`` rollouts per context, each group contiguous, as the sampler lays them out) receives
    each context's truth repeated ``G`` times. Every clip is ``valid``.
    """

    def __init__(self, R: Tensor | None = None, t: Tensor | None = None, depth: Tensor | None = None, K=None):
        self._truth: tuple[Tensor, Tensor, Tensor, Tensor] | None = None
        if R is not None:
            self.bind({"R": R, "t": t, "depth": depth, "K": K})

    def bind(self, batch: Mapping[str, Tensor]) -> OracleGeometryEvaluator:
        missing = [k for k in ("R", "t", "depth", "K") if batch.get(k) is None]
        if missing:
            raise KeyError(
                f"OracleGeometryEvaluator.bind needs the batch keys R, t, depth, K; missing {missing}"
            )
        R, t, depth, K = batch["R"], batch["t"], batch["depth"], batch["K"]
        if R.ndim != 4 or t.ndim != 3 or depth.ndim != 4:
            raise ValueError(
                "OracleGeometryEvaluator expects batched truth R (B, T, 3, 3), t (B, T, 3), "
                "depth (B, T, H, W); "
                f"got {tuple(R.shape)}, {tuple(t.shape)}, {tuple(depth.shape)}"
            )
        if K.ndim == 3:
            K = K[:, None].expand(-1, R.shape[1], 3, 3)  # (B, T, 3, 3)
        self._truth = (R, t, depth, K)
        return self

    def to(self, device: torch.device | str) -> OracleGeometryEvaluator:
        if self._truth is not None:
            self._truth = tuple(x.to(device) for x in self._truth)
        return self

    def __call__(self, video: Tensor) -> GeometryEstimate:
        check_video(video, "OracleGeometryEvaluator")
        if self._truth is None:
            raise RuntimeError(
                "OracleGeometryEvaluator has no ground truth: call bind(batch) before evaluating"
            )
        R, t, depth, K = self._truth
        N, T = video.shape[:2]
        B = R.shape[0]
        if T != R.shape[1] or N % B:
            raise ValueError(
                f"video has {N} clips of {T} frames but the bound truth is {B} clips of {R.shape[1]} frames; "
                "bind the batch these rollouts were generated from"
            )
        G = N // B
        R, t, depth, K = (x.repeat_interleave(G, 0).to(video.device) for x in (R, t, depth, K))
        valid = torch.ones(N, dtype=torch.bool, device=video.device)
        return GeometryEstimate(R=R, t=t, depth=depth, K=K, metric_scale=None, valid=valid)
