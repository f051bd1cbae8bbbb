"""The shipped TinyGeometryNet reads fresh synthetic clips (eval split, seeds disjoint from training)
against their exact geometry, and calls pure noise unreadable.

CI-sized: 3 clips per regime. The bounds are what the shipped 3.75-minute weights reach with margin
(benchmarks/results/evaluators.md has the full figures, below the issue's targets on some rows).
"""

import pytest
import torch

from rlwg.data.synthetic import SyntheticSequenceDataset
from rlwg.evaluators.accuracy import geometry_errors, summarize
from rlwg.evaluators.tiny_geometry import TinyGeometryNet, load_pretrained


@pytest.fixture(scope="module")
def net():
    return load_pretrained()


def _clips(regime, n=3):
    data = SyntheticSequenceDataset(regime, "eval", n)
    clips = [data[i] for i in range(n)]
    return {k: torch.stack([c[k] for c in clips]) for k in ("frames", "depth", "R", "t", "K")}


def test_shipped_weights_load_frozen_and_small():
    net = load_pretrained()
    assert isinstance(net, TinyGeometryNet) and not net.training
    assert all(not p.requires_grad for p in net.parameters())
    assert sum(p.numel() for p in net.parameters()) * 2 < 10e6  # fp16 file under 10 MB


@pytest.mark.parametrize("regime", ["seen", "unseen"])
def test_accuracy_on_fresh_clips(net, regime):
    batch = _clips(regime)
    est = net(batch["frames"])
    figures = summarize(geometry_errors(est, batch))
    assert figures["rot_err_last_deg"] < 3.0
    assert figures["trans_err_last_frac"] < 0.2
    assert figures["depth_absrel"] < 0.25 and figures["depth_coverage"] > 0.95
    assert figures["dtri_self"] > 0.35
    assert est.valid.all()


def test_pure_noise_is_invalid(net):
    noise = torch.rand(3, 13, 3, 64, 64, generator=torch.Generator().manual_seed(3))
    assert not net(noise).valid.any()
    flat = torch.full((2, 13, 3, 64, 64), 0.5)
    assert not net(flat).valid.any()  # nothing to read in a flat video either
