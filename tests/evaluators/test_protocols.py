"""The output dataclasses check their shapes, and every evaluator satisfies its protocol."""

import pytest
import torch

from rlwg.evaluators import GeometryEstimate, GeometryEvaluator, VideoEvaluator, VideoScores
from rlwg.evaluators.oracle import OracleGeometryEvaluator
from rlwg.evaluators.proxy_video import ProxyVideoQuality
from rlwg.evaluators.tiny_geometry import TinyGeometryNet


def _estimate(B=2, T=4, H=8, W=8, **over):
    kw = dict(
        R=torch.eye(3).expand(B, T, 3, 3),
        t=torch.zeros(B, T, 3),
        depth=torch.ones(B, T, H, W),
        K=torch.eye(3).expand(B, T, 3, 3),
        metric_scale=None,
        valid=torch.ones(B, dtype=torch.bool),
    )
    kw.update(over)
    return GeometryEstimate(**kw)


def test_geometry_estimate_accepts_the_documented_shapes():
    est = _estimate(metric_scale=torch.ones(2))
    assert est.depth.shape == (2, 4, 8, 8)


@pytest.mark.parametrize(
    "field, bad",
    [
        ("t", torch.zeros(2, 4, 2)),
        ("K", torch.eye(3).expand(2, 3, 3, 3)),
        ("depth", torch.ones(2, 8, 8)),
        ("metric_scale", torch.ones(3)),
        ("valid", torch.ones(2)),
    ],
)
def test_geometry_estimate_rejects_wrong_shapes_with_the_field_name(field, bad):
    with pytest.raises(ValueError, match=field):
        _estimate(**{field: bad})


def test_video_scores_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="s_vis"):
        VideoScores(torch.ones(2), torch.ones(3))


def _conformance(evaluator, video):
    B, T, _, H, W = video.shape
    if isinstance(evaluator, GeometryEvaluator) and not isinstance(evaluator, ProxyVideoQuality):
        est = evaluator(video)
        assert isinstance(est, GeometryEstimate)
        assert est.R.shape == (B, T, 3, 3) and est.t.shape == (B, T, 3) and est.K.shape == (B, T, 3, 3)
        assert est.valid.dtype == torch.bool and est.valid.shape == (B,)
        eye = torch.eye(3).expand(B, T, 3, 3)
        assert torch.allclose(est.R @ est.R.transpose(-1, -2), eye, atol=1e-5)
        assert torch.allclose(torch.linalg.det(est.R), torch.ones(B, T), atol=1e-5)
        assert torch.allclose(est.R[:, 0], torch.eye(3).expand(B, 3, 3), atol=1e-6)
        assert torch.allclose(est.t[:, 0], torch.zeros(B, 3), atol=1e-6)
    else:
        scores = evaluator(video)
        assert isinstance(scores, VideoScores)
        assert scores.s_vis.shape == (B,) and scores.s_mot.shape == (B,)
        assert ((scores.s_vis >= 0) & (scores.s_vis <= 1) & (scores.s_mot >= 0) & (scores.s_mot <= 1)).all()


def test_tiny_geometry_net_conforms():
    net = TinyGeometryNet(dim=32, depth=2, heads=2, widths=(8, 8, 16)).eval()
    _conformance(net, torch.rand(2, 5, 3, 64, 64))
    # other resolutions are resized to the net's: depth and K come back at 64 x 64
    est = net(torch.rand(1, 3, 3, 48, 80))
    assert est.depth.shape == (1, 3, 64, 64) and est.metric_scale is None


def test_tiny_geometry_net_refuses_training_mode_calls_and_bad_videos():
    net = TinyGeometryNet(dim=32, depth=2, heads=2, widths=(8, 8, 16))
    with pytest.raises(RuntimeError, match="eval"):
        net(torch.rand(1, 3, 3, 64, 64))
    net.eval()
    with pytest.raises(ValueError, match=r"\(B, T, 3, H, W\)"):
        net(torch.rand(3, 3, 64, 64))
    with pytest.raises(ValueError, match="uint8"):
        net(torch.zeros(1, 3, 3, 64, 64, dtype=torch.uint8))


def test_oracle_and_proxy_conform():
    B, T, H, W = 2, 5, 16, 16
    angles = torch.rand(B, T) * 0.3
    c, s = angles.cos(), angles.sin()
    R = torch.zeros(B, T, 3, 3)
    R[..., 0, 0], R[..., 0, 2], R[..., 1, 1], R[..., 2, 0], R[..., 2, 2] = c, s, 1, -s, c
    R[:, 0] = torch.eye(3)
    t = torch.randn(B, T, 3)
    t[:, 0] = 0
    oracle = OracleGeometryEvaluator().bind(
        {"R": R, "t": t, "depth": torch.rand(B, T, H, W) + 1, "K": torch.eye(3).expand(B, 3, 3)}
    )
    video = torch.rand(B, T, 3, H, W)
    assert isinstance(oracle, GeometryEvaluator)
    _conformance(oracle, video)
    proxy = ProxyVideoQuality()
    assert isinstance(proxy, VideoEvaluator)
    _conformance(proxy, video)
