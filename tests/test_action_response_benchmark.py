"""benchmarks/action_response.py: its readings by hand, and the true renders read as moving as commanded."""

import math

import pytest
import torch


@pytest.fixture
def bench(load_benchmark):
    return load_benchmark("action_response")


def test_along_and_angle_and_scaling_by_hand(bench):
    t_cmd = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 2.0]]])  # (1, 2, 3)
    t_read = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 5.0, 1.0]]])  # 1 m along z, 5 m across the command
    assert bench.along(t_read, t_cmd).item() == pytest.approx(2.0 / 5.0)
    c, s = math.cos(0.3), math.sin(0.3)
    R = torch.eye(3).repeat(1, 2, 1, 1)
    R[0, 1] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    assert bench.angle(R).item() == pytest.approx(0.3, abs=1e-6)
    a = torch.arange(12.0).view(1, 2, 6)
    out = bench.scaled(a, trans=2.0, rot=0.0)
    assert torch.equal(out[..., :3], 2 * a[..., :3]) and not out[..., 3:].any()
    iv = bench.interval([1.0, 2.0, 3.0])
    assert iv["mean"] == 2.0 and iv["half_width"] == pytest.approx(4.3027 * 1.0 / math.sqrt(3), rel=1e-4)


def test_true_renders_read_as_moving_as_commanded(bench):
    """End to end on 2 contexts and a 1-step sampler: the evaluator reads the re-rendered world's motion
    at 0, 1 and 2 times the speed as about 0, 1 and 2 commands (its own error, the reference row)."""
    torch.set_num_threads(2)
    out = bench.main(["--sequences", "2", "--steps", "1", "--device", "cpu"])
    truth = out["summary"]["truth/translation"]
    assert abs(truth["at_0"]["mean"]) < 0.1
    assert 0.8 < truth["at_1"]["mean"] < 1.2 and 1.6 < truth["at_2"]["mean"] < 2.4
    pixel = "model/translation (pixels)"
    assert set(out["summary"]) == {"model/translation", "model/rotation", "truth/translation", pixel}
    assert out["summary"][pixel]["beta"]["n"] == 2 and out["summary"][pixel]["norm_ratio"]["mean"] >= 0
    assert all(len(v) == 2 for v in out["per_sequence"]["model"]["rotation"].values())


def test_pixel_response_by_hand(bench):
    torch.manual_seed(0)
    d_true = torch.randn(3, 4, 3, 8, 8)
    other = torch.randn(3, 4, 3, 8, 8)
    other -= (
        (other[:, 1:] * d_true[:, 1:]).flatten(1).sum(-1).view(3, 1, 1, 1, 1)
        / d_true[:, 1:].flatten(1).square().sum(-1).view(3, 1, 1, 1, 1)
        * d_true
    )  # orthogonal to the true change over frames 1..
    beta, ratio = bench.pixel_response(0.5 * d_true, d_true)
    assert beta == pytest.approx([0.5] * 3) and ratio == pytest.approx([0.5] * 3)
    beta, _ = bench.pixel_response(other, d_true)
    assert beta == pytest.approx([0.0] * 3, abs=1e-6)
    # frame 0 (the shared context) does not count
    first = torch.zeros_like(d_true)
    first[:, 0] = 1.0
    beta, ratio = bench.pixel_response(first, d_true)
    assert beta == [0.0] * 3 and ratio == [0.0] * 3
