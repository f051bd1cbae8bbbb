"""benchmarks/action_incentive.py: the path speed by hand, and a wider speed range in the data makes
ignoring the translation cost more on the same clips (the renderer's own answer)."""

import pytest
import torch


@pytest.fixture
def bench(load_benchmark):
    return load_benchmark("action_incentive")


def test_forward_speed_by_hand(bench):
    t = torch.tensor([[0.0, 0.0, 0.0], [3.0, 9.0, 4.0], [3.0, -1.0, 5.0]])  # the bob (y) is left out
    assert bench.forward_speed(t) == pytest.approx((5.0 + 1.0) / 2)


def test_wider_speeds_cost_more_to_ignore(bench):
    fixed = bench.main(["--sequences", "4"])
    wide = bench.main(["--sequences", "4", "--speed-scale", "0.25", "2.0"])
    assert wide["speed_m_per_frame"]["cv"] > 2 * fixed["speed_m_per_frame"]["cv"]
    cost = "translation ignored"
    assert wide["summary"][cost]["mean"] > 2 * fixed["summary"][cost]["mean"]
    # turning and the rest of the clip are the same draws: ignoring the rotation costs about the same
    rot = "rotation ignored"
    assert wide["summary"][rot]["mean"] == pytest.approx(fixed["summary"][rot]["mean"], rel=0.3)
    assert all(v > 0 for row in fixed["per_sequence"].values() for v in row)
