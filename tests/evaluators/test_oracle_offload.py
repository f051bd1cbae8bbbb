"""The oracle returns exactly what it was bound to; Offloadable keeps results identical."""

import pytest
import torch

from rlwg.evaluators.offload import Offloadable
from rlwg.evaluators.oracle import OracleGeometryEvaluator
from rlwg.evaluators.proxy_video import ProxyVideoQuality
from rlwg.evaluators.tiny_geometry import TinyGeometryNet


def _truth(B=2, T=4, H=8, W=8):
    R = torch.linalg.qr(torch.randn(B, T, 3, 3)).Q
    R = R * torch.linalg.det(R)[..., None, None]  # proper rotations
    R[:, 0] = torch.eye(3)
    t = torch.randn(B, T, 3)
    t[:, 0] = 0
    K = torch.tensor([[40.0, 0, 3.5], [0, 40.0, 3.5], [0, 0, 1]]).expand(B, 3, 3)
    return {"R": R, "t": t, "depth": torch.rand(B, T, H, W) + 0.5, "K": K}


def test_oracle_repeats_each_context_over_its_contiguous_group():
    truth = _truth()
    est = OracleGeometryEvaluator(**truth)(torch.rand(6, 4, 3, 8, 8))  # G = 3 rollouts per context
    for i in range(6):
        assert torch.equal(est.R[i], truth["R"][i // 3]) and torch.equal(est.t[i], truth["t"][i // 3])
        assert torch.equal(est.depth[i], truth["depth"][i // 3])
        assert torch.equal(est.K[i], truth["K"][i // 3].expand(4, 3, 3))
    assert est.valid.all() and est.metric_scale is None


def test_oracle_errors_are_clear():
    with pytest.raises(RuntimeError, match="bind"):
        OracleGeometryEvaluator()(torch.rand(1, 4, 3, 8, 8))
    with pytest.raises(KeyError, match="depth"):
        OracleGeometryEvaluator().bind({"R": torch.eye(3), "t": torch.zeros(3), "K": torch.eye(3)})
    with pytest.raises(ValueError, match="bind the batch"):
        OracleGeometryEvaluator(**_truth())(torch.rand(3, 4, 3, 8, 8))


class _Recorder(torch.nn.Module):
    """A module-evaluator that records where its parameters are at call time."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.randn(3))
        self.seen = []

    def __call__(self, video):
        self.seen.append(self.w.device)
        return video.mean() * self.w


def test_offload_moves_for_the_call_and_back(monkeypatch):
    rec = _Recorder()
    moves = []
    real_to = rec.to
    monkeypatch.setattr(rec, "to", lambda d: moves.append(torch.device(d)) or real_to(d))
    wrapped = Offloadable(rec, device="cpu", offload_device="cpu")
    wrapped(torch.rand(1, 3, 3, 4, 4))
    assert moves == [torch.device("cpu")] * 3  # offload at wrap, then to device and back for the call
    Offloadable(rec, device="cpu", offload=False)(torch.rand(1, 3, 3, 4, 4))
    assert len(moves) == 4  # no offload: only the move to the compute device


def test_offload_rejects_non_evaluators():
    with pytest.raises(TypeError, match="to\\(device\\)"):
        Offloadable(lambda v: v)


def _all_fields(est):
    return [est.R, est.t, est.depth, est.K, est.valid]


def test_offloaded_results_identical_on_cpu():
    net = TinyGeometryNet(dim=32, depth=2, heads=2, widths=(8, 8, 16)).eval()
    video = torch.rand(2, 4, 3, 64, 64)
    direct = net(video)
    wrapped = Offloadable(net, device="cpu")
    for a, b in zip(_all_fields(direct), _all_fields(wrapped(video))):
        assert torch.equal(a, b)


@pytest.mark.gpu
def test_offload_to_cuda_and_back_keeps_results_identical():
    net = TinyGeometryNet(dim=32, depth=2, heads=2, widths=(8, 8, 16)).eval()
    video = torch.rand(2, 4, 3, 64, 64)
    on_gpu = net.to("cuda")(video.cuda())
    net.to("cpu")
    wrapped = Offloadable(net, device="cuda")
    first, second = wrapped(video), wrapped(video)
    assert next(net.parameters()).device.type == "cpu"  # back on the CPU between calls
    for a, b, c in zip(_all_fields(on_gpu), _all_fields(first), _all_fields(second)):
        assert torch.equal(a, b) and torch.equal(a, c)
    proxy = Offloadable(ProxyVideoQuality(), device="cuda")
    assert proxy(video).s_vis.device.type == "cuda"
