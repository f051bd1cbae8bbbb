"""Readability as a reward term of the group advantage (``group_advantages(..., unreadable_weight=w)``).

With ``w = 0`` the advantage is docs/conventions.md's eq. 10 with invalid rollouts excluded; with ``w > 0``
an unreadable rollout of a mixed group gets a negative advantage. The reference below is written from
the rule in ``rlwg.rewards.advantage``'s docstring, one group at a time in numpy float64.
"""

import numpy as np
import pytest
import torch

from rlwg.rewards import group_advantages


def numpy_readability_advantages(r: np.ndarray, G: int, w: np.ndarray, w_u: float) -> np.ndarray:
    N, K = r.shape
    out = np.zeros(N)
    for g in range(N // G):
        block = r[g * G : (g + 1) * G]
        ok = np.isfinite(block).all(axis=1)
        s = np.zeros(G)
        if ok.sum() > 0:
            good = block[ok]
            for k in range(K):
                sd = good[:, k].std()
                if sd >= 1e-8:
                    s[ok] += w[k] * (good[:, k] - good[:, k].mean()) / sd
        u = ok.astype(np.float64)
        if u.std() >= 1e-8:
            s += w_u * (u - u.mean()) / u.std()
        if s.std() >= 1e-8:
            out[g * G : (g + 1) * G] = (s - s.mean()) / s.std()
    return out


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("w_u", [0.5, 1.0, 3.0])
def test_matches_numpy_reference(seed, w_u):
    rng = np.random.default_rng(seed)
    G, groups, K = 4, 8, 3
    r = rng.normal(size=(groups * G, K)) * rng.uniform(0.1, 10, size=K)
    r[rng.random(groups * G) < 0.3, 0] = np.nan  # unreadable rollouts (every geometric reward NaN)
    r[G : 2 * G, 1] = np.nan  # an all-unreadable group
    r[2 * G : 3 * G, 2] = 1.5  # a zero-variance reward inside one group
    w = rng.uniform(0.2, 2.0, size=K)
    adv, _ = group_advantages(torch.from_numpy(r), G, weights=w.tolist(), unreadable_weight=w_u)
    np.testing.assert_allclose(
        adv.numpy(), numpy_readability_advantages(r, G, w, w_u), rtol=1e-10, atol=1e-12
    )


def test_zero_weight_is_conventions_eq9_and_pure_groups_are_unchanged():
    torch.manual_seed(0)
    r = torch.randn(12, 2)
    r[1, 0] = float("nan")  # group 0 mixes one unreadable rollout
    r[4:8] = float("nan")  # group 1 is all unreadable
    plain, _ = group_advantages(r, 4)
    zero, _ = group_advantages(r, 4, unreadable_weight=0.0)
    torch.testing.assert_close(zero, plain)
    on, stats = group_advantages(r, 4, unreadable_weight=1.0)
    torch.testing.assert_close(on[8:], plain[8:])  # an all-readable group: eq. 10 exactly
    assert torch.equal(on[4:8], torch.zeros(4))  # an all-unreadable group teaches nothing
    assert on[1] < 0 and on[1] == on[:4].min()  # the unreadable rollout is the group's worst
    assert on[:4].sum().abs() < 1e-6 and plain[1] == 0
    assert stats.invalid_ratio.item() == pytest.approx(5 / 12)


def test_readable_rollouts_keep_their_order():
    r = torch.tensor([[1.0], [float("nan")], [3.0], [2.0]])
    adv, _ = group_advantages(r, 4, unreadable_weight=1.0)
    assert adv[1] < adv[0] < adv[3] < adv[2]


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), "1"])
def test_bad_weight_raises(bad):
    with pytest.raises(ValueError, match="unreadable_weight"):
        group_advantages(torch.zeros(4, 1), 4, unreadable_weight=bad)
