"""Adapters convert each real model's documented outputs into our conventions.

Each stand-in below writes the true geometry in the model's own convention (MapAnything: OpenCV
cam-to-world 4x4 in an arbitrary world frame; VGGT: camera-from-world 3x4 extrinsics in its pose
encoding; VideoAlign: standardised VQ/MQ/TA dicts read from video files), computed independently in
float64, and the adapter must give back the truth relative to frame 0.
"""

import math

import cv2
import pytest
import torch

from rlwg.evaluators.adapters import (
    MapAnythingEvaluator,
    VGGTEvaluator,
    VideoAlignEvaluator,
    mapanything_to_estimate,
    vggt_to_estimate,
    videoalign_to_scores,
)
from rlwg.evaluators.adapters.mapanything import IMAGENET_MEAN, IMAGENET_STD
from rlwg.geometry import euler_to_matrix


def _truth(B=2, T=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    ang = (torch.rand(B, T, 3, generator=g, dtype=torch.float64) - 0.5) * 0.6
    ang[:, 0] = 0
    R = euler_to_matrix(ang[..., 0], ang[..., 1], ang[..., 2])  # (B, T, 3, 3)
    t = torch.randn(B, T, 3, generator=g, dtype=torch.float64)
    t[:, 0] = 0
    return R, t


def _homogeneous(R, t):
    M = torch.zeros(*R.shape[:-2], 4, 4, dtype=R.dtype)
    M[..., :3, :3], M[..., :3, 3], M[..., 3, 3] = R, t, 1
    return M


def _world_from_cam(R, t, seed=1):
    """cam-to-world of every frame in a random world frame: ``W_t = W_0 @ T_0t``."""
    g = torch.Generator().manual_seed(seed)
    B = R.shape[0]
    a = torch.rand(B, 3, generator=g, dtype=torch.float64) * 2 - 1
    W0 = _homogeneous(
        euler_to_matrix(a[:, 0], a[:, 1], a[:, 2]), torch.randn(B, 3, generator=g, dtype=torch.float64)
    )
    return W0[:, None] @ _homogeneous(R, t)  # (B, T, 4, 4)


class MapAnythingStandIn(torch.nn.Module):
    """Produces ``infer``'s documented per-view outputs for known geometry and checks its inputs."""

    def __init__(self, R, t, H, W):
        super().__init__()
        self.poses = _world_from_cam(R, t)  # (B, T, 4, 4)
        self.depth = torch.rand(R.shape[0], R.shape[1], H, W, dtype=torch.float64) * 9 + 1
        self.K = torch.tensor([[100.0, 0, W / 2], [0, 90.0, H / 2], [0, 0, 1]], dtype=torch.float64)
        self.seen_views = None

    def infer(self, views, **kwargs):
        self.seen_views = views
        out = []
        for i, view in enumerate(views):
            B = view["img"].shape[0]
            out.append(
                {
                    "camera_poses": self.poses[:, i].float(),
                    "depth_z": self.depth[:, i, ..., None].float(),
                    "intrinsics": self.K.expand(B, 3, 3).float(),
                    "mask": torch.ones(B, *self.depth.shape[-2:], 1, dtype=torch.bool),
                    "metric_scaling_factor": torch.full((B,), 2.5),
                    "conf": torch.ones(B, *self.depth.shape[-2:]),
                }
            )
        return out


def test_mapanything_poses_depth_and_intrinsics_come_back_in_our_convention():
    R, t = _truth()
    model = MapAnythingStandIn(R, t, 28, 42)
    video = torch.rand(2, 5, 3, 64, 96)
    est = MapAnythingEvaluator(model=model, resolution=(28, 42))(video)
    assert torch.allclose(est.R.double(), R, atol=1e-5) and torch.allclose(est.t.double(), t, atol=1e-5)
    assert torch.allclose(est.depth.double(), model.depth, atol=1e-5)
    assert torch.allclose(est.K[0, 3].double(), model.K) and est.metric_scale is None and est.valid.all()
    img = model.seen_views[0]["img"]  # DINOv2-normalised, resized frames
    assert img.shape == (2, 3, 28, 42) and model.seen_views[0]["data_norm_type"] == ["dinov2"] * 2
    mean, std = torch.tensor(IMAGENET_MEAN).view(3, 1, 1), torch.tensor(IMAGENET_STD).view(3, 1, 1)
    back = img * std + mean
    assert back.min() >= -1e-5 and back.max() <= 1 + 1e-5


def test_mapanything_masks_and_non_finite_outputs_make_clips_invalid():
    R, t = _truth()
    model = MapAnythingStandIn(R, t, 8, 8)
    preds = model.infer([{"img": torch.zeros(2, 3, 8, 8)}] * 5)
    preds[2]["camera_poses"][1, 0, 3] = float("nan")
    for p in preds:
        p["mask"][0, :, :4] = False  # half of clip 0 masked: still valid at 5%
    est = mapanything_to_estimate(preds)
    assert est.valid.tolist() == [True, False]
    assert (est.depth[0, :, :, :4] == 0).all()  # masked pixels become invalid depth
    for p in preds:
        p["mask"][0] = False
    assert not mapanything_to_estimate(preds).valid[0]
    with pytest.raises(KeyError, match="depth_z"):
        mapanything_to_estimate([{"camera_poses": torch.eye(4)[None], "intrinsics": torch.eye(3)[None]}])


def _quat_xyzw(Rm):
    """Rotation matrix -> unit quaternion (x, y, z, w), the order of VGGT's pose encoding (float64)."""
    w = torch.sqrt(1 + Rm[..., 0, 0] + Rm[..., 1, 1] + Rm[..., 2, 2]).clamp_min(1e-12) / 2
    x = (Rm[..., 2, 1] - Rm[..., 1, 2]) / (4 * w)
    y = (Rm[..., 0, 2] - Rm[..., 2, 0]) / (4 * w)
    z = (Rm[..., 1, 0] - Rm[..., 0, 1]) / (4 * w)
    return torch.stack([x, y, z, w], -1)


def _pose_encoding_to_extri_intri(pose_enc, image_size_hw):
    """VGGT's documented decoding of ``absT_quaR_FoV``: ``[T(3), quat xyzw(4), fov_h, fov_w]``."""
    T, q, fov_h, fov_w = pose_enc[..., :3], pose_enc[..., 3:7], pose_enc[..., 7], pose_enc[..., 8]
    x, y, z, w = q.unbind(-1)
    Rm = torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    H, W = image_size_hw
    K = torch.zeros(*pose_enc.shape[:-1], 3, 3, dtype=pose_enc.dtype)
    K[..., 0, 0] = (W / 2) / torch.tan(fov_w / 2)
    K[..., 1, 1] = (H / 2) / torch.tan(fov_h / 2)
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = W / 2, H / 2, 1
    return torch.cat([Rm, T[..., None]], -1), K


class VGGTStandIn(torch.nn.Module):
    """Returns VGGT's documented outputs (``pose_enc`` of camera-from-world extrinsics, depth, conf)."""

    def __init__(self, R, t, H, W):
        super().__init__()
        E = torch.linalg.inv(_world_from_cam(R, t))  # (B, T, 4, 4) camera-from-world
        fov = torch.full(R.shape[:2], 1.1, dtype=torch.float64)
        self.pose_enc = torch.cat(
            [E[..., :3, 3], _quat_xyzw(E[..., :3, :3]), fov[..., None], fov[..., None]], -1
        )
        self.depth = torch.rand(*R.shape[:2], H, W, 1, dtype=torch.float64) + 1

    def forward(self, images):
        assert images.ndim == 5 and images.min() >= 0 and images.max() <= 1  # VGGT reads [0, 1] frames
        conf = torch.full(self.depth.shape[:-1], 3.0)
        return {"pose_enc": self.pose_enc.float(), "depth": self.depth.float(), "depth_conf": conf}


def test_vggt_camera_from_world_extrinsics_are_inverted_and_rereferenced():
    R, t = _truth(seed=3)
    model = VGGTStandIn(R, t, 14, 28)
    ev = VGGTEvaluator(
        model=model, resolution=(14, 28), pose_encoding_to_extri_intri=_pose_encoding_to_extri_intri
    )
    est = ev(torch.rand(2, 5, 3, 32, 32))
    assert torch.allclose(est.R.double(), R, atol=1e-5) and torch.allclose(est.t.double(), t, atol=1e-4)
    assert torch.allclose(est.depth.double(), model.depth[..., 0], atol=1e-6) and est.valid.all()
    assert math.isclose(float(est.K[0, 0, 0, 0]), 14 / math.tan(0.55), rel_tol=1e-5)


def test_vggt_low_confidence_is_invalid():
    R, t = _truth()
    E = torch.linalg.inv(_world_from_cam(R, t))[..., :3, :]
    conf = torch.ones(2, 5, 4, 4) * torch.tensor([2.0, 0.5]).view(2, 1, 1, 1)
    est = vggt_to_estimate(
        E, torch.eye(3).expand(2, 5, 3, 3), torch.ones(2, 5, 4, 4), conf, min_confidence=1.0
    )
    assert est.valid.tolist() == [True, False]


class VideoAlignStandIn:
    """Reads the MP4s it is given (as VideoAlign does) and scores brightness (VQ) and frame count (MQ)."""

    def __init__(self):
        self.calls = []

    def reward(self, video_paths, prompts, fps=None, num_frames=None, max_pixels=None, use_norm=True):
        self.calls.append((list(video_paths), list(prompts), fps, use_norm))
        out = []
        for path in video_paths:
            cap, frames = cv2.VideoCapture(path), []
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                frames.append(frame)
            mean = sum(float(f.mean()) for f in frames) / len(frames) / 255
            out.append({"VQ": (mean - 0.5) * 10, "MQ": float(len(frames)) - 5, "TA": 0.0})
        return out


def test_videoalign_reads_written_videos_and_maps_vq_mq_to_unit_interval():
    video = torch.stack([torch.full((5, 3, 32, 32), 0.2), torch.full((5, 3, 32, 32), 0.8)])
    stand_in = VideoAlignStandIn()
    scores = VideoAlignEvaluator(inferencer=stand_in, prompt="a walk", fps=4.0)(video)
    paths, prompts, fps, use_norm = stand_in.calls[0]
    assert len(paths) == 2 and prompts == ["a walk"] * 2 and fps == 4.0 and use_norm
    expected_vq = torch.sigmoid(torch.tensor([(0.2 - 0.5) * 10, (0.8 - 0.5) * 10]))
    assert torch.allclose(scores.s_vis, expected_vq, atol=0.1)  # MP4 is lossy: brightness to ~1%
    assert torch.allclose(scores.s_mot, torch.sigmoid(torch.zeros(2)))  # all 5 frames were written
    raw = videoalign_to_scores([{"VQ": -1.5, "MQ": 2.0, "TA": 0}], unit="none")
    assert raw.s_vis.item() == -1.5 and raw.s_mot.item() == 2.0
    with pytest.raises(ValueError, match="unit"):
        videoalign_to_scores([{"VQ": 0, "MQ": 0}], unit="softmax")
    with pytest.raises(KeyError, match="MQ"):
        videoalign_to_scores([{"VQ": 0}])


def test_missing_files_and_packages_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="MapAnything checkpoint"):
        MapAnythingEvaluator(checkpoint=str(tmp_path / "missing"))
    with pytest.raises(ImportError, match="MapAnything"):
        MapAnythingEvaluator(checkpoint=str(tmp_path))
    with pytest.raises(FileNotFoundError, match="VGGT weights"):
        VGGTEvaluator(weights=str(tmp_path / "vggt.pt"))
    (tmp_path / "vggt.pt").write_bytes(b"")
    with pytest.raises(ImportError, match="vggt"):
        VGGTEvaluator(weights=str(tmp_path / "vggt.pt"))
    with pytest.raises(FileNotFoundError, match="model_config.json"):
        VideoAlignEvaluator(checkpoint=str(tmp_path))
    (tmp_path / "model_config.json").write_text("{}")
    with pytest.raises(ImportError, match="VideoAlign"):
        VideoAlignEvaluator(checkpoint=str(tmp_path), repo=str(tmp_path))
