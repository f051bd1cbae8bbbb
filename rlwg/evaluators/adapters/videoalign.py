"""VideoAlign's VideoReward (Liu et al. 2025), the paper's video evaluator, behind :class:`VideoEvaluator`.

``VideoVLMRewardInference(checkpoint_dir, device=..., dtype=...)`` from the VideoAlign repository's
``inference.py`` reads video files and ``reward(paths, prompts, use_norm=...)`` returns one dict per
video with ``VQ`` (visual), ``MQ`` (motion) and ``TA`` (text alignment) scores; with ``use_norm``
they are standardised with the checkpoint's own mean and std. The paper uses VQ and MQ as
``s_vis``, ``s_mot`` in [0, 1]: ``unit="sigmoid"`` (default) maps the standardised scores through a
logistic, ``unit="none"`` passes them through unchanged. Rollouts are written to temporary MP4s.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from rlwg.evaluators.adapters._common import require, require_file
from rlwg.evaluators.protocols import VideoScores, check_video

UNITS = ("sigmoid", "none")


def videoalign_to_scores(rewards: list[dict], unit: str = "sigmoid") -> VideoScores:
    """Standardised ``[{"VQ", "MQ", "TA"}, ...]`` -> ``VideoScores`` with ``s_vis = VQ``, ``s_mot = MQ``."""
    if unit not in UNITS:
        raise ValueError(f"unit must be one of {UNITS}, got {unit!r}")
    for i, r in enumerate(rewards):
        if "VQ" not in r or "MQ" not in r:
            raise KeyError(f"VideoAlign reward {i} lacks VQ/MQ (keys: {sorted(r)})")
    vq = torch.tensor([float(r["VQ"]) for r in rewards])  # (B,)
    mq = torch.tensor([float(r["MQ"]) for r in rewards])  # (B,)
    if unit == "sigmoid":
        vq, mq = torch.sigmoid(vq), torch.sigmoid(mq)
    return VideoScores(s_vis=vq, s_mot=mq)


def write_mp4(video: Tensor, directory: Path, fps: float) -> list[str]:
    """One MP4 per clip of ``video (B, T, 3, H, W)`` through OpenCV; returns the paths."""
    frames = (
        (video.detach().float().clamp(0, 1) * 255)
        .round()
        .to(torch.uint8)
        .permute(0, 1, 3, 4, 2)
        .cpu()
        .numpy()
    )
    paths = []
    for b, clip in enumerate(frames):
        path = directory / f"rollout_{b:04d}.mp4"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, clip.shape[2:0:-1])
        if not writer.isOpened():
            raise RuntimeError(f"OpenCV could not open an MP4 writer for {path}")
        for frame in clip:
            writer.write(np.ascontiguousarray(frame[..., ::-1]))
        writer.release()
        paths.append(str(path))
    return paths


class VideoAlignEvaluator:
    """VideoReward from a local checkpoint folder (with ``model_config.json``) and a VideoAlign checkout.

    ``repo`` is the path of a clone of github.com/KwaiVGI/VideoAlign (its ``inference.py`` is imported
    from there); ``inferencer`` may be given instead (anything with that ``reward`` method).
    """

    def __init__(
        self,
        checkpoint: str | None = None,
        repo: str | None = None,
        inferencer=None,
        device: str = "cuda",
        prompt: str = "",
        fps: float = 4.0,
        unit: str = "sigmoid",
    ):
        if unit not in UNITS:
            raise ValueError(f"unit must be one of {UNITS}, got {unit!r}")
        if inferencer is None:
            if checkpoint is None:
                raise ValueError("VideoAlignEvaluator needs checkpoint= (a local folder) or inferencer=")
            require_file(Path(checkpoint) / "model_config.json", "VideoAlign checkpoint (model_config.json)")
            hint = "clone github.com/KwaiVGI/VideoAlign, install its requirements, pass repo=<its path>"
            module = require("inference", "VideoAlign", hint, path=repo)
            inferencer = module.VideoVLMRewardInference(checkpoint, device=device, dtype=torch.bfloat16)
        self.inferencer, self.prompt, self.fps, self.unit = inferencer, prompt, fps, unit

    def to(self, device) -> VideoAlignEvaluator:
        model = getattr(self.inferencer, "model", None)
        if model is not None:
            model.to(device)
            self.inferencer.device = device
        return self

    @torch.no_grad()
    def __call__(self, video: Tensor) -> VideoScores:
        check_video(video, "VideoAlignEvaluator")
        with tempfile.TemporaryDirectory(prefix="rlwg_videoalign_") as tmp:
            paths = write_mp4(video, Path(tmp), self.fps)
            rewards = self.inferencer.reward(paths, [self.prompt] * len(paths), fps=self.fps, use_norm=True)
        if len(rewards) != video.shape[0] or any(not math.isfinite(float(r["VQ"])) for r in rewards):
            raise RuntimeError(
                f"VideoAlign returned {len(rewards)} rewards for {video.shape[0]} videos or NaN"
            )
        return videoalign_to_scores(rewards, self.unit).to(video.device)
