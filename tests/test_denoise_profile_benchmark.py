"""benchmarks/denoise_profile.py: its references against their definitions, and a fresh context_edm model
(zero output) denoises exactly as the Gaussian posterior mean (the parametrisation's known answer)."""

import pytest
import torch

from rlwg.models import ActionDiT, save_pretrained


@pytest.fixture
def bench(load_benchmark):
    return load_benchmark("denoise_profile")


def test_scores_by_hand(bench):
    torch.manual_seed(0)
    x0 = torch.rand(2, 3, 3, 8, 8) * 2 - 1
    eps = torch.randn_like(x0)
    # an estimate that keeps half of the noise: MSE in [0, 1] pixels = mean((eps / 2)^2) / 4, error = noise
    s = bench.scores(x0 + 0.5 * eps, x0, eps)
    assert s["mse"] == pytest.approx((0.25 * eps[:, :, 1:]).square().mean().item(), rel=1e-6)
    assert s["noise_corr"] == pytest.approx(1.0, abs=1e-9)
    # a constant offset per 4 x 4 block has no detail above the block mean
    blocky = bench.block_mean(torch.randn_like(x0))
    assert bench.scores(x0 + blocky, x0, eps)["hf_share"] == pytest.approx(0.0, abs=1e-12)


def test_fresh_context_edm_model_is_the_posterior_mean_and_denoises(bench, tmp_path):
    model = ActionDiT(patch_size=8, dim=32, depth=1, heads=2, parametrisation="context_edm", residual_std=0.5)
    save_pretrained(model, tmp_path / "fresh", dtype=torch.float32)
    out = bench.main(
        ["--models", str(tmp_path / "fresh"), "--sequences", "2", "--times", "0.1", "0.7", "--device", "cpu"]
    )
    rows = out["rows"]
    for t in ("0.1", "0.7"):
        got, ref = rows[str(tmp_path / "fresh")][t], rows[bench.POSTERIOR][t]
        assert got["mse"] == pytest.approx(ref["mse"], rel=1e-4)
        assert got["noise_corr"] == pytest.approx(ref["noise_corr"], abs=1e-4)
        # no denoising leaves all of the noise in the error (corr 1 / sqrt(1 + var x0)), more than it
        raw = rows[bench.NO_DENOISING][t]
        assert raw["noise_corr"] > 0.8 and raw["mse"] > ref["mse"]
    assert rows[bench.NO_DENOISING]["0.7"]["mse"] > rows[bench.NO_DENOISING]["0.1"]["mse"]


def test_bad_arguments_are_refused(bench):
    with pytest.raises(SystemExit):
        bench.main(["--times", "0", "--sequences", "1"])
    with pytest.raises(SystemExit):
        bench.main(["--sequences", "0"])


def test_ablated_commands_are_worth_nothing_to_a_model_that_ignores_them(bench, tmp_path):
    # a fresh model's output is exactly 0 (adaLN-Zero): zeroing a part of its command changes nothing
    model = ActionDiT(patch_size=8, dim=32, depth=1, heads=2, parametrisation="context_x")
    save_pretrained(model, tmp_path / "fresh", dtype=torch.float32)
    name = str(tmp_path / "fresh")
    out = bench.main(["--models", name, "--sequences", "1", "--times", "0.5", "--ablate", "--device", "cpu"])
    rows = out["rows"]
    assert set(rows) >= {name, name + bench.NO_TRANSLATION, name + bench.NO_ROTATION}
    for label in (bench.NO_TRANSLATION, bench.NO_ROTATION):
        assert rows[name + label]["0.5"] == rows[name]["0.5"]
    # with every weight set the actions act, and zeroing either part moves the estimate
    torch.manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.05)
    save_pretrained(model, tmp_path / "used", dtype=torch.float32)
    used = str(tmp_path / "used")
    rows = bench.main(
        ["--models", used, "--sequences", "1", "--times", "0.5", "--ablate", "--device", "cpu"]
    )["rows"]
    for label in (bench.NO_TRANSLATION, bench.NO_ROTATION):
        assert rows[used + label]["0.5"]["mse"] != rows[used]["0.5"]["mse"]
