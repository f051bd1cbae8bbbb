"""The shipped TinyGeometryNet reads fresh synthetic clips (eval split, seeds disjoint from training)
against their exact geometry, and calls pure noise unreadable.

CI-sized: 3 clips per regime (the first 3 of each regime's ``eval`` split). The bounds are what the
shipped session-4 weights (7.25-minute run, 1122 steps) reach on these clips, measured on the CPU, with
margin: ``rot < ~1.45x``, ``trans < ~1.45x``, ``AbsRel < ~1.4x`` the measured value and ``DTRI`` above
~0.86x of it. Measured (network + refinement): seen rot 1.36 deg, trans 0.120 of the path, AbsRel
0.191, DTRI 0.601; unseen 1.66 deg, 0.050, 0.147, 0.593. The previous (3.75-minute) weights reach DTRI
0.50 / 0.48 here and fail the DTRI bounds. benchmarks/results/evaluators.md has the full figures (some
rows are still short of the issue's targets: rotation, AbsRel, seen translation).
"""

import pytest
import torch

from rlwg.data.synthetic import SyntheticSequenceDataset
from rlwg.evaluators.tiny_geometry import TinyGeometryNet, load_pretrained
from rlwg.metrics.functional.geometry_accuracy import geometry_errors, summarize


@pytest.fixture(scope="module")
def net():
    return load_pretrained()


# regime -> (rot deg <, trans / path <, AbsRel <, DTRI >)
BOUNDS = {"seen": (2.0, 0.17, 0.26, 0.52), "unseen": (2.4, 0.075, 0.21, 0.51)}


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
    rot, trans, absrel, dtri = BOUNDS[regime]
    assert figures["rot_err_last_deg"] < rot, figures
    assert figures["trans_err_last_frac"] < trans, figures
    assert figures["depth_absrel"] < absrel and figures["depth_coverage"] > 0.98, figures
    assert figures["dtri_self"] > dtri, figures
    assert est.valid.all()


def test_pure_noise_is_invalid(net):
    noise = torch.rand(3, 13, 3, 64, 64, generator=torch.Generator().manual_seed(3))
    assert not net(noise).valid.any()
    flat = torch.full((2, 13, 3, 64, 64), 0.5)
    assert not net(flat).valid.any()  # nothing to read in a flat video either
