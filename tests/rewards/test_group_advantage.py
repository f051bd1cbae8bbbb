import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from rlwg.rewards import group_advantages


def numpy_advantages(r: np.ndarray, G: int, w: np.ndarray) -> np.ndarray:
    """Eq. 10 as docs/conventions.md states it, one group and one reward at a time, float64."""
    N, K = r.shape
    out = np.zeros(N)
    for g in range(N // G):
        block = r[g * G : (g + 1) * G]
        ok = np.isfinite(block).all(axis=1)
        if not ok.any():
            continue
        good = block[ok]
        s = np.zeros(len(good))
        for k in range(K):
            sd = good[:, k].std()
            if sd >= 1e-8:
                s += w[k] * (good[:, k] - good[:, k].mean()) / sd
        if s.std() >= 1e-8:
            out[g * G + np.flatnonzero(ok)] = (s - s.mean()) / s.std()
    return out


def test_hand_computed_single_reward():
    adv, _ = group_advantages(torch.tensor([[1.0], [2.0], [3.0], [4.0]]), 4)
    expected = torch.tensor([-3.0, -1.0, 1.0, 3.0]) / math.sqrt(5.0)
    torch.testing.assert_close(adv, expected)


def test_hand_computed_two_rewards_and_weights():
    r = {"a": torch.tensor([0.0, 0.0, 1.0, 1.0]), "b": torch.tensor([0.0, 1.0, 0.0, 1.0])}
    adv, _ = group_advantages(r, 4)
    # z_a = (-1, -1, 1, 1), z_b = (-1, 1, -1, 1): s = (-2, 0, 0, 2), std sqrt(2)
    torch.testing.assert_close(adv, torch.tensor([-1.0, 0.0, 0.0, 1.0]) * math.sqrt(2.0))
    adv, _ = group_advantages(r, 4, weights={"a": 2.0})
    # s = (-3, -1, 1, 3), std sqrt(5)
    torch.testing.assert_close(adv, torch.tensor([-3.0, -1.0, 1.0, 3.0]) / math.sqrt(5.0))
    adv_seq, _ = group_advantages(torch.stack([r["a"], r["b"]], dim=1), 4, weights=[2.0, 1.0])
    torch.testing.assert_close(adv_seq, adv)


@pytest.mark.parametrize("seed", range(5))
def test_matches_numpy_reference_with_invalid_rollouts(seed):
    rng = np.random.default_rng(seed)
    G, groups, K = 6, 5, 3
    r = rng.normal(size=(groups * G, K)) * rng.uniform(0.1, 10, size=K)
    r[rng.random(r.shape) < 0.08] = np.nan
    r[rng.random(r.shape) < 0.03] = np.inf
    r[G : 2 * G, 1] = 3.0  # a zero-variance reward inside one group
    w = rng.uniform(0.2, 2.0, size=K)
    adv, stats = group_advantages(torch.from_numpy(r), G, weights=w.tolist())
    assert adv.dtype == torch.float64
    np.testing.assert_allclose(adv.numpy(), numpy_advantages(r, G, w), rtol=1e-12, atol=1e-12)
    ok = np.isfinite(r).all(axis=1)
    assert stats.invalid_ratio.item() == pytest.approx(1 - ok.mean())
    for k in range(K):
        assert stats.reward_mean[f"r{k}"].item() == pytest.approx(r[ok, k].mean())
        assert stats.reward_std[f"r{k}"].item() == pytest.approx(r[ok, k].std())
    assert stats.reward_zero_std_ratio["r1"].item() >= 1 / groups


def test_invariant_to_shift_and_positive_scale_of_one_reward():
    torch.manual_seed(1)
    r = torch.randn(24, 3, dtype=torch.float64)
    base, _ = group_advantages(r, 8)
    moved = r.clone()
    moved[:, 0] += 123.0
    moved[:, 2] *= 0.01
    adv, _ = group_advantages(moved, 8)
    torch.testing.assert_close(adv, base, rtol=1e-10, atol=1e-10)


def test_group_statistics_and_group_independence():
    torch.manual_seed(2)
    r = torch.randn(20, 2)
    adv, _ = group_advantages(r, 5)
    per_group = adv.reshape(4, 5).double()
    torch.testing.assert_close(per_group.mean(1), torch.zeros(4, dtype=torch.float64), atol=1e-6, rtol=0)
    torch.testing.assert_close(per_group.std(1, correction=0), torch.ones(4, dtype=torch.float64))
    # Groups are independent: permuting whole groups permutes their advantages.
    order = torch.tensor([2, 0, 3, 1])
    swapped = r.reshape(4, 5, 2)[order].reshape(20, 2)
    adv_swapped, _ = group_advantages(swapped, 5)
    torch.testing.assert_close(adv_swapped, adv.reshape(4, 5)[order].reshape(20))


def test_zero_variance_reward_contributes_nothing():
    torch.manual_seed(3)
    a = torch.randn(8)
    only_a, _ = group_advantages({"a": a}, 8)
    with_const, stats = group_advantages({"a": a, "c": torch.full((8,), 0.7)}, 8)
    torch.testing.assert_close(with_const, only_a)
    assert stats.reward_zero_std_ratio["c"].item() == 1.0
    assert stats.reward_zero_std_ratio["a"].item() == 0.0
    assert stats.zero_std_ratio.item() == 0.0


def test_zero_variance_group_gets_zero_advantage():
    r = torch.cat([torch.full((4, 2), 5.0), torch.randn(4, 2)])
    adv, stats = group_advantages(r, 4)
    assert torch.equal(adv[:4], torch.zeros(4))
    assert adv[4:].abs().sum() > 0
    assert stats.zero_std_ratio.item() == 0.5


def test_opposed_rewards_cancel_to_zero_std():
    # Two rewards that are exact opposites sum to s = 0 in every rollout: the group teaches nothing.
    a = torch.randn(6)
    adv, stats = group_advantages({"a": a, "b": -a}, 6)
    assert torch.equal(adv, torch.zeros(6))
    assert stats.zero_std_ratio.item() == 1.0


def test_invalid_rollouts_are_excluded_from_the_baseline():
    torch.manual_seed(4)
    r = torch.randn(6, 2)
    r[1, 0] = float("nan")
    r[4, 1] = float("inf")
    adv, stats = group_advantages(r, 6)
    keep = torch.tensor([0, 2, 3, 5])
    alone, _ = group_advantages(r[keep], 4)
    torch.testing.assert_close(adv[keep], alone)
    assert adv[1] == 0 and adv[4] == 0
    assert stats.invalid_ratio.item() == pytest.approx(2 / 6)
    assert torch.isfinite(torch.stack(list(stats.reward_mean.values()))).all()


def test_all_invalid_and_single_valid_groups():
    r = torch.tensor([[float("nan")], [float("-inf")], [1.0], [float("nan")], [0.0], [2.0]])
    adv, stats = group_advantages(r, 2)
    torch.testing.assert_close(adv, torch.tensor([0.0, 0.0, 0.0, 0.0, -1.0, 1.0]))
    assert stats.invalid_ratio.item() == pytest.approx(0.5)
    assert stats.zero_std_ratio.item() == pytest.approx(2 / 3)
    assert stats.reward_mean["r0"].item() == pytest.approx(1.0)


def test_dict_names_in_stats_and_log_dict():
    r = {"trans": torch.tensor([-1.0, -2.0, -3.0, -4.0]), "video": torch.tensor([0.1, 0.5, 0.4, 0.2])}
    adv, stats = group_advantages(r, 2)
    logs = stats.as_dict("train/")
    assert logs["train/reward/trans/mean"].item() == pytest.approx(-2.5)
    assert logs["train/reward/video/std"].item() == pytest.approx(np.std([0.1, 0.5, 0.4, 0.2]), rel=1e-6)
    assert logs["train/reward/trans/group_std"].item() == pytest.approx(0.5)
    assert set(logs) >= {"train/zero_std_ratio", "train/invalid_ratio"}
    assert adv.dtype == torch.float32


def test_integer_rewards_give_float_advantages():
    adv, _ = group_advantages(torch.tensor([[0], [1], [1], [0]]), 2)
    assert adv.dtype == torch.float32
    torch.testing.assert_close(adv, torch.tensor([-1.0, 1.0, 1.0, -1.0]))


@pytest.mark.parametrize(
    ("rewards", "group_size", "weights", "match"),
    [
        (torch.zeros(6, 2), 4, None, "multiple of group_size"),
        (torch.zeros(6, 2), 0, None, "positive int"),
        (torch.zeros(6), 3, None, r"\(N, K\)"),
        (torch.zeros(6, 2), 3, [1.0], "2 rewards"),
        (torch.zeros(6, 2), 3, [1.0, float("nan")], "finite"),
        ({"a": torch.zeros(6)}, 3, {"b": 1.0}, "not among the rewards"),
        ({"a": torch.zeros(6), "b": torch.zeros(4)}, 2, None, "same N"),
        ({}, 2, None, "at least one reward"),
        ([1.0, 2.0], 2, None, "tensor"),
    ],
)
def test_bad_inputs_raise_clear_errors(rewards, group_size, weights, match):
    with pytest.raises((ValueError, TypeError), match=match):
        group_advantages(rewards, group_size, weights)


@settings(max_examples=60, deadline=None)
@given(
    data=st.data(),
    groups=st.integers(1, 4),
    G=st.integers(2, 6),
    K=st.integers(1, 4),
)
def test_property_affine_invariance_and_unit_groups(data, groups, G, K):
    # Integer rewards: a group std is either 0 or at least ~1/G, far from the 1e-8 threshold.
    values = data.draw(st.lists(st.integers(-50, 50), min_size=groups * G * K, max_size=groups * G * K))
    r = torch.tensor(values, dtype=torch.float64).reshape(groups * G, K)
    f64 = torch.float64
    scale = torch.tensor(data.draw(st.lists(st.floats(0.1, 10.0), min_size=K, max_size=K)), dtype=f64)
    shift = torch.tensor(data.draw(st.lists(st.floats(-1e3, 1e3), min_size=K, max_size=K)), dtype=f64)
    adv, _ = group_advantages(r, G)
    moved, _ = group_advantages(r * scale + shift, G)
    torch.testing.assert_close(moved, adv, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(adv.numpy(), numpy_advantages(r.numpy(), G, np.ones(K)), rtol=1e-9, atol=1e-9)
    per_group = adv.reshape(groups, G)
    live = per_group.abs().sum(1) > 0
    n_live = int(live.sum())
    if n_live:
        torch.testing.assert_close(per_group[live].mean(1), torch.zeros(n_live, dtype=f64), atol=1e-9, rtol=0)
        torch.testing.assert_close(per_group[live].std(1, correction=0), torch.ones(n_live, dtype=f64))


def _loo_reference(r, G, w):
    """Naive float64 loops of leave_one_out_advantages' definition."""
    N, K = len(r), len(r[0])
    valid = [all(math.isfinite(x) for x in row) for row in r]
    cols = [[r[i][k] for i in range(N) if valid[i]] for k in range(K)]
    mean = [sum(c) / len(c) for c in cols]
    std = [math.sqrt(sum((x - m) ** 2 for x in c) / len(c)) for c, m in zip(cols, mean)]
    s = [
        sum(w[k] * ((r[i][k] - mean[k]) / std[k] if std[k] >= 1e-8 else 0.0) for k in range(K))
        if valid[i]
        else None
        for i in range(N)
    ]
    floor = min(x for x in s if x is not None)
    batch_mean = sum(x for x in s if x is not None) / sum(valid)
    s = [floor if x is None else x for x in s]
    out = []
    for g in range(N // G):
        idx = range(g * G, (g + 1) * G)
        if not any(valid[i] for i in idx):
            out += [floor - batch_mean] * G
            continue
        for i in idx:
            out.append(s[i] - sum(s[j] for j in idx if j != i) / (G - 1))
    return out


def test_leave_one_out_matches_reference_and_punishes_unreadable_groups():
    from rlwg.rewards import leave_one_out_advantages

    g = torch.Generator().manual_seed(3)
    r = torch.randn(12, 3, generator=g, dtype=torch.float64)
    r[1, 0] = float("nan")  # a mixed group
    r[8:12, 2] = float("inf")  # a group with no readable rollout
    w = [1.0, 0.5, 2.0]
    got = leave_one_out_advantages(r, 4, w)
    torch.testing.assert_close(got, torch.tensor(_loo_reference(r.tolist(), 4, w), dtype=torch.float64))
    assert (got[8:] < 0).all() and got[1] <= got[[0, 2, 3]].min()
    readable = torch.randn(8, 2, generator=g, dtype=torch.float64)
    assert torch.allclose(
        leave_one_out_advantages(readable, 4).reshape(2, 4).sum(1), torch.zeros(2, dtype=torch.float64)
    )
    assert (leave_one_out_advantages(torch.full((4, 1), float("nan")), 2) == 0).all()
    with pytest.raises(ValueError, match="group_size"):
        leave_one_out_advantages(readable, 1)


def test_batch_advantages_picks_the_baseline_and_its_trained_rollouts():
    from rlwg.rewards import batch_advantages, group_advantages, leave_one_out_advantages

    scores = {"a": torch.tensor([1.0, float("nan"), 3.0, 0.5]), "b": torch.tensor([0.0, 1.0, 2.0, 2.0])}
    video = torch.zeros(4, 2, 3, 2, 2)
    video[3, 1] = float("nan")  # rollout 3: its video is not finite, so it is never trained
    adv, stats, valid, trained = batch_advantages(scores, video, 2, {"a": 1.0, "b": 2.0}, "leave_one_out")
    torch.testing.assert_close(adv, leave_one_out_advantages(scores, 2, {"a": 1.0, "b": 2.0}))
    assert valid.tolist() == [True, False, True, True] and trained.tolist() == [True, True, True, False]
    ref, _ = group_advantages(scores, 2, {"a": 1.0, "b": 2.0})
    adv, _, _, trained = batch_advantages(scores, video, 2, {"a": 1.0, "b": 2.0})
    torch.testing.assert_close(adv, ref)
    assert trained.tolist() == [True, False, True, True]
    with pytest.raises(ValueError, match="baseline must be one of"):
        batch_advantages(scores, video, 2, baseline="median")
    with pytest.raises(ValueError, match="unreadable_weight 0"):
        batch_advantages(scores, video, 2, baseline="leave_one_out", unreadable_weight=1.0)
