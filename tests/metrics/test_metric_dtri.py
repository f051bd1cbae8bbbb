import math
import pickle

import numpy as np
import pytest
import torch
from _references import intrinsics, numpy_dtri_counts, random_pairs

from rlwg.metrics import DTRI
from rlwg.metrics.functional import dtri


def reference_counts(d_src, d_tgt, R, t, K, gamma=0.03):
    counts = [
        numpy_dtri_counts(
            d_src[i].numpy(), d_tgt[i].numpy(), R[i].numpy(), t[i].numpy(), K[i].numpy(), K[i].numpy(), gamma
        )
        for i in range(d_src.shape[0])
    ]
    return np.array(counts, dtype=np.float64)


@pytest.mark.parametrize("gamma", [0.0103, 0.03, 0.1])
def test_functional_matches_numpy_loop(gamma):
    d_src, d_tgt, R, t, K = random_pairs(6)
    counts = reference_counts(d_src, d_tgt, R, t, K, gamma)
    pooled = dtri(d_src, d_tgt, R, t, K, K, gamma=gamma)
    per_pair = dtri(d_src, d_tgt, R, t, K, K, gamma=gamma, per_pair=True)
    assert pooled.dtype == torch.float32 and pooled.ndim == 0
    assert pooled.item() == pytest.approx(counts[:, 0].sum() / counts[:, 1].sum(), rel=1e-6)
    assert per_pair.item() == pytest.approx(np.mean(counts[:, 0] / counts[:, 1]), rel=1e-6)
    assert 0 < pooled.item() < 1  # the random pairs hold both inliers and outliers


def test_identity_pair_is_all_inliers_and_empty_pair_is_nan():
    H, W = 6, 8
    depth = 1.0 + torch.rand(2, H, W, dtype=torch.float64)
    R, t, K = (
        torch.eye(3, dtype=torch.float64).expand(2, 3, 3),
        torch.zeros(2, 3, dtype=torch.float64),
        intrinsics(H, W),
    )
    assert dtri(depth, depth, R, t, K, K).item() == 1.0
    empty = torch.full((2, H, W), float("nan"), dtype=torch.float64)
    # no valid pixel is no evidence: NaN, as the pose metrics and rewards say it
    assert math.isnan(dtri(empty, depth, R, t, K, K).item())
    assert math.isnan(dtri(empty, depth, R, t, K, K, per_pair=True).item())
    one_empty = torch.stack([depth[0], empty[0]])  # pooled: the evidence of pair 0; per pair: undefined
    assert dtri(one_empty, depth, R, t, K, K).item() == 1.0
    assert math.isnan(dtri(one_empty, depth, R, t, K, K, per_pair=True).item())


@pytest.mark.parametrize("per_pair", [False, True])
def test_batches_accumulate_to_the_one_shot_value(per_pair):
    d_src, d_tgt, R, t, K = random_pairs(10, seed=1)
    metric = DTRI(per_pair=per_pair)
    for sl in (slice(0, 3), slice(3, 4), slice(4, 10)):
        metric.update(d_src[sl], d_tgt[sl], R[sl], t[sl], K[sl], K[sl])
    expected = dtri(d_src, d_tgt, R, t, K, K, per_pair=per_pair)
    torch.testing.assert_close(metric.compute(), expected)
    # forward returns the batch's own value while accumulating
    metric.reset()
    batch = metric(d_src[:4], d_tgt[:4], R[:4], t[:4], K[:4], K[:4])
    torch.testing.assert_close(
        batch, dtri(d_src[:4], d_tgt[:4], R[:4], t[:4], K[:4], K[:4], per_pair=per_pair)
    )


def test_pooled_and_per_pair_differ_when_pairs_differ_in_size():
    H, W = 6, 8
    K = intrinsics(H, W)
    d = torch.full((2, H, W), 2.0, dtype=torch.float64)
    d_tgt = d.clone()
    d_tgt[1] = 3.0  # pair 1 is all outliers
    d[1, :, 2:] = float("nan")  # ... and has a quarter of the valid pixels of pair 0
    R, t = torch.eye(3, dtype=torch.float64).expand(2, 3, 3), torch.zeros(2, 3, dtype=torch.float64)
    assert dtri(d, d_tgt, R, t, K, K).item() == pytest.approx(48 / 60)
    assert dtri(d, d_tgt, R, t, K, K, per_pair=True).item() == pytest.approx(0.5)


def test_reset_and_pickle():
    d_src, d_tgt, R, t, K = random_pairs(4, seed=2)
    for per_pair in (False, True):
        metric = DTRI(gamma=0.05, per_pair=per_pair)
        metric.update(d_src, d_tgt, R, t, K, K)
        clone = pickle.loads(pickle.dumps(metric))
        torch.testing.assert_close(clone.compute(), metric.compute())
        assert clone.gamma == 0.05 and clone.per_pair is per_pair
        metric.reset()
        with pytest.warns(UserWarning, match="before the ``update``"):
            assert math.isnan(metric.compute().item())
        metric.update(d_src[:2], d_tgt[:2], R[:2], t[:2], K[:2], K[:2])
        torch.testing.assert_close(
            metric.compute(),
            dtri(d_src[:2], d_tgt[:2], R[:2], t[:2], K[:2], K[:2], gamma=0.05, per_pair=per_pair),
        )


def test_class_attributes():
    assert DTRI.higher_is_better is True
    assert DTRI.is_differentiable is False
    assert DTRI.full_state_update is False


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"gamma": 0.0}, "gamma"), ({"min_depth": -1.0}, "min_depth"), ({"sampling": "cubic"}, "sampling")],
)
def test_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DTRI(**kwargs)


def test_bad_inputs():
    d_src, d_tgt, R, t, K = random_pairs(3, seed=3)
    metric = DTRI()
    with pytest.raises(ValueError, match=r"\(N, H, W\)"):
        metric.update(d_src[0], d_tgt[0], R, t, K, K)
    with pytest.raises(ValueError, match="K_src"):
        metric.update(d_src, d_tgt, R, t, K[:2], K)
    with pytest.raises(ValueError, match="R must have shape"):
        metric.update(d_src, d_tgt, R[:2], t, K, K)
    with pytest.raises(ValueError, match="floating"):
        metric.update(d_src.long(), d_tgt, R, t, K, K)
    with pytest.raises(ValueError, match="metric's state is on cpu"):
        metric.update(d_src.to("meta"), d_tgt, R, t, K, K)
