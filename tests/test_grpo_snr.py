"""The estimators of benchmarks/grpo_snr.py on a Gaussian model whose per-rollout r2 is exact.

Per-rollout gradients ``g = mu + e``, ``e ~ N(0, diag(lam))``; a batch of ``n`` rollouts has the vector
``x = mu + e_bar`` with ``e_bar ~ N(0, diag(lam) / n)``, so ``r2 = ||mu||^2 / sum(lam)`` exactly.
"""

import math

import pytest
import torch


def draw(reps, K, n, r2, lam, gen):
    """``(reps, K, d)`` batch vectors with signal ``||mu||^2 = r2 sum(lam)`` along a random direction."""
    d = lam.numel()
    mu = torch.randn(d, generator=gen, dtype=torch.float64)
    mu = mu / mu.norm() * math.sqrt(r2 * float(lam.sum()))
    noise = torch.randn(reps, K, d, generator=gen, dtype=torch.float64) * (lam / n).sqrt()
    return mu + noise


def spectrum(d, kind):
    lam = torch.ones(d, dtype=torch.float64) if kind == "isotropic" else 1.0 / torch.arange(1, d + 1).double()
    return lam / lam.sum()


@pytest.fixture
def snr(load_benchmark):
    return load_benchmark("grpo_snr")


def test_pairwise_parts_unbiased_against_exact_moments(snr):
    """The U-statistic and the centred trace hit ||mu||^2 and tr C / n (independent of the estimator's
    algebra: the truth comes from the generating model)."""
    gen = torch.Generator().manual_seed(1)
    lam, n, r2 = spectrum(400, "decaying"), 16, 6e-3
    X = draw(2000, 8, n, r2, lam, gen)
    parts = [snr.pairwise_parts(x @ x.T) for x in X]
    signal = torch.stack([p[0] for p in parts])
    noise = torch.stack([p[1] for p in parts])
    true_signal, true_noise = r2 * float(lam.sum()), float(lam.sum()) / n
    assert abs(signal.mean() - true_signal) < 4 * signal.std() / math.sqrt(len(signal))
    assert abs(noise.mean() - true_noise) < 4 * noise.std() / math.sqrt(len(noise))


@pytest.mark.parametrize("kind", ["isotropic", "decaying"])
@pytest.mark.parametrize("r2", [0.0, 6e-4, 6e-3])
def test_pairwise_interval_covers_the_true_r2(snr, kind, r2):
    """95 % intervals of the pairwise r2 cover the exact r2 in 88-100 % of 200 independent experiments
    (conservative where the noise has few directions), and the estimate has no bias beyond its noise."""
    gen = torch.Generator().manual_seed(2)
    lam, n, K = spectrum(1000, kind), 16, 24
    X = draw(200, K, n, r2, lam, gen)
    cis = [snr.pairwise_interval(x @ x.T, n) for x in X]
    hits = sum(c["lo"] <= r2 <= c["hi"] for c in cis)
    est = torch.tensor([c["estimate"] for c in cis])
    assert 0.88 <= hits / len(X), hits / len(X)
    assert abs(est.mean() - r2) < 4 * est.std() / math.sqrt(len(est))


def test_jackknife_overstates_a_degenerate_u_statistic(snr):
    """Why the pairwise interval is Hoeffding's and not the jackknife's: with no signal the jackknife's
    standard error of the U-statistic is about sqrt(2) times the true spread, the analytic one is not."""
    gen = torch.Generator().manual_seed(7)
    lam, n, K = spectrum(1000, "isotropic"), 16, 24
    X = draw(200, K, n, 0.0, lam, gen)
    est, jk = zip(*[snr.jackknife(lambda g: snr.pairwise_r2(g, n), [x @ x.T]) for x in X])
    an = [snr.pairwise_interval(x @ x.T, n)["se"] for x in X]
    spread = torch.tensor(est).std()
    assert 1.2 < torch.tensor(jk).pow(2).mean().sqrt() / spread < 1.6
    assert 0.85 < torch.tensor(an).pow(2).mean().sqrt() / spread < 1.2


def test_split_half_agrees_with_pairwise(snr):
    """Both estimators land on the exact r2 on average, and on one experiment they agree within the
    pairwise interval's width."""
    gen = torch.Generator().manual_seed(3)
    lam, n, K, r2 = spectrum(2000, "isotropic"), 16, 24, 3e-3
    X = draw(40, K, n, r2, lam, gen)
    pw = torch.tensor([snr.pairwise_r2(x @ x.T, n) for x in X])
    sh = torch.tensor([snr.split_half_r2(x @ x.T, n, splits=50) for x in X])
    assert abs(pw.mean() - r2) < 0.1 * r2
    assert abs(sh.mean() - r2) < 0.15 * r2
    assert (pw - sh).abs().mean() < 0.5 * pw.std() + 0.1 * r2


@pytest.mark.parametrize("d, K", [(1000, 24), (100, 110)])
def test_batch_count_tells_6e4_from_0_and_6e3(snr, d, K):
    """Batches of 16 rollouts: with the noise over d_eff = 1000 directions 24 batches suffice; over the
    d_eff = 100 measured on the SFT model's gradient (grpo_snr.md) it takes the 110 batches the results
    recommend. Then the intervals of r2 = 6e-4 exclude 0 and 6e-3 in most experiments, and those of
    r2 = 0 and 6e-3 exclude 6e-4."""
    gen = torch.Generator().manual_seed(4)
    lam, n = spectrum(d, "isotropic"), 16
    for r2, excluded in ((6e-4, (0.0, 6e-3)), (0.0, (6e-4,)), (6e-3, (6e-4,))):
        X = draw(60, K, n, r2, lam, gen)
        cis = [snr.pairwise_interval(x @ x.T, n) for x in X]
        for value in excluded:
            apart = sum(not (c["lo"] <= value <= c["hi"]) for c in cis) / len(cis)
            assert apart >= 0.8, (r2, value, apart)


def test_effective_dimension_of_known_spectra(snr):
    """``(tr C)^2 / tr C^2`` is d for isotropic noise and sum(1/j)^2 / sum(1/j^2) for the 1/j spectrum."""
    gen = torch.Generator().manual_seed(5)
    for kind in ("isotropic", "decaying"):
        lam = spectrum(300, kind)
        true = float(lam.sum() ** 2 / (lam**2).sum())
        X = draw(1, 64, 16, 0.0, lam, gen)[0]
        assert abs(snr.effective_dimension(X @ X.T) / true - 1) < 0.35


def test_paired_ratio_of_a_scaled_copy_is_exact(snr):
    """A lever that only rescales every batch vector has ratio 1 with zero jackknife spread."""
    gen = torch.Generator().manual_seed(6)
    X = draw(1, 12, 16, 1e-2, spectrum(200, "isotropic"), gen)[0]
    g = X @ X.T
    ci = snr.interval(lambda a, b: snr.pairwise_r2(a, 16) / snr.pairwise_r2(b, 16), [4.0 * g, g])
    assert ci["estimate"] == pytest.approx(1.0) and ci["se"] < 1e-9


def test_interval_needs_enough_batches(snr):
    with pytest.raises(ValueError, match="K >= 2"):
        snr.pairwise_parts(torch.ones(1, 1))
    with pytest.raises(ValueError, match="at least 3 batches"):
        snr.pairwise_interval(torch.eye(2), 16)


def test_pooling_independent_batch_sets(snr):
    """Two equally precise estimates pool to their mean with the standard error over sqrt 2; a much less
    precise one barely moves the pooled estimate."""
    a, b = {"estimate": 1e-3, "se": 4e-4}, {"estimate": 3e-3, "se": 4e-4}
    p = snr.pool([a, b])
    assert p["estimate"] == pytest.approx(2e-3) and p["se"] == pytest.approx(4e-4 / math.sqrt(2))
    q = snr.pool([a, {"estimate": 1.0, "se": 1.0}])
    assert q["estimate"] == pytest.approx(1e-3, rel=1e-3)


def test_analyse_a_per_batch_run_with_named_levers(snr, tmp_path):
    """``analyse`` on a ``record --per-batch --advantages`` folder: only the recorded advantage levers get
    rows, the advantage x parameter combination is computed on its groups, and a lever whose direction is
    a scaled copy of today's has r2 ratio exactly 1 (r2 does not depend on the scale of the update)."""
    import argparse
    import json

    gen = torch.Generator().manual_seed(3)
    groups = ["action", "adaln", "attn", "embed", "final", "mlp", "lora"]
    (tmp_path / "meta.json").write_text(json.dumps({"group_size": 4, "per_batch": True}))
    for b in range(6):
        today = {g: torch.randn(16, generator=gen) + 0.5 for g in groups}
        sketch = {"eq9 (today)": today, "leave-one-out, batch floor": {g: 3.0 * v for g, v in today.items()}}
        torch.save({"sketch_batch": sketch, "seconds": {"total": 1.0}}, tmp_path / f"batch_{b:04d}.pt")
    out = tmp_path / "analysis.json"
    snr.cmd_analyse(argparse.Namespace(runs=[tmp_path], json=out, truth=False))
    rows = {r["lever"]: r for r in json.loads(out.read_text())["rows"]}
    assert "leave-one-out, T only" not in rows  # not recorded
    loo = rows["leave-one-out, batch floor"]
    assert loo["ratio_to_today"]["estimate"] == pytest.approx(1.0)
    combo = rows["leave-one-out, batch floor, action pathway + adaLN"]
    same = rows["eq9 (today), action pathway + adaLN"]
    assert combo["pairwise"]["estimate"] == pytest.approx(same["pairwise"]["estimate"])
    assert combo["batches"] == 6 and combo["rollouts_per_batch"] == 16


def test_library_patterns_select_the_benchmark_s_lever_groups(snr):
    """``update.trained_parameters``'s named patterns train exactly the groups the signal was measured on."""
    import re

    from rlwg.models import ActionDiT_CPU
    from rlwg.training.grpo_options import ACTION_ADALN, ACTION_PATHWAY

    model = ActionDiT_CPU(dim=48, depth=2, heads=2, adaln_rank=8, camera_rays=True)
    names = [name for name, _ in model.named_parameters()]
    levers = ((ACTION_PATHWAY, "action embedder only"), (ACTION_ADALN, "action pathway + adaLN"))
    for pattern, lever in levers:
        groups = set(snr.PARAMETER_LEVERS[lever])
        chosen = {n for n in names if re.match(pattern, n)}
        assert chosen == {n for n in names if snr.parameter_group(n) in groups}, lever
        assert chosen and any(n.startswith("ray_embed") for n in chosen)
